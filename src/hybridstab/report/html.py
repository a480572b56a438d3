"""``summary.json`` and a self-contained ``report.html`` for a run folder.

``summary.json`` (format ``hybridstab-summary/2``): ``model``; ``gait`` (figures on the exact
orbit); ``analysis`` (ρ(A11), ρ(A22) at (ξ0, η0), the separation check); ``controller`` and
``observer`` (``rho_initial``, ``rho_final``, ``iterations``, ``method``, ``finished``,
``target``, ``met``, ``paper``: the paper's numbers); ``transient`` (the observer's
kick refinement: ``kick_initial``, ``kick_final``, ``kick_target``, ``met``,
``rho_final``, ``rho_max``, ``iterations``, ``finished``; null when not run); ``start``
(the controller's start refinement, the same fields and ``errors``; absent when not run);
``h2`` (the controller's H2 refinement, the same fields and ``inputs``, ``norm``,
``norms``, ``candidate`` and ``candidates``, its starts: empty for one; absent when not
run);
``separation`` at the final (ξ, η);
``simulation`` (``steps``, ``fell``, ``fall``, ``section_error`` and ``estimation_error``
per step, ``initial_estimation_error`` ‖x(0) − x̂(0)‖, ``section_error_ratio`` (last over
step 1), ``estimation_error_ratio`` (last over the initial) and ``converged``: the
acceptance of a 100-step walk, section error ≤ 1e-6× step 1's and estimation error
≤ 1e-8× the initial); ``robustness`` (when the folder holds a study of its present gait
and design: ``settings`` and per family and magnitude ``walked``, ``successes``,
``success_rate``, ``wilson_95``, ``median_failure_step``, ``causes``, ``falls_at_start``;
``{"stale": true}``
for a study of another design); ``timings`` per stage; ``figures`` (file names);
``versions`` of the packages.

``report.html`` embeds every figure as a data URI (PNG, and the animation as GIF), so it is
one file that opens anywhere. On load, a short script marks ``<body data-figures-loaded>``
with the number of images the browser decoded, which the tests read in headless Chromium.
"""

from __future__ import annotations

import base64
import html
import importlib.metadata
import json
import multiprocessing
import platform
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

from ..control import NominalOrbit
from ..design.stabilize import H2_START_SCALE
from ..gait.orbit import ExactOrbit, orbit_profile
from ..storage import atomic_write
from . import animation, figures
from .animation import WalkFrames, render_walk, walk_frames
from .results import Results

FORMAT = "hybridstab-summary/2"
PACKAGES = ("hybridstab", "numpy", "scipy", "casadi", "cvxpy", "clarabel", "matplotlib")
#: Coordinates of the paper's Fig. 2, where the model has them.
PORTRAITS = ("torso_yaw", "torso_roll", "torso_pitch", "stance_hip_roll")


def versions() -> dict[str, str]:
    found = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


def _design_part(record: dict | None, name: str) -> dict | None:
    if record is None:
        return None
    target = figures.TARGET[name]
    r0, r1, n = figures.PAPER[name]
    its = record["iterations"]
    return {
        "method": record["method"],
        "rho_initial": record["rho_initial"],
        "rho_final": record["rho_final"],
        "iterations": len(its),
        "finished": record["finished"],
        "target": target,
        "met": bool(record["rho_final"] <= target),
        "certificate_min_eig": record.get("certificate_min_eig_final"),
        "transient_growth": next(
            (it.get("transient_growth") for it in reversed(its) if it["accepted"]), None
        ),
        "seconds": float(sum(sum(it["seconds"].values()) for it in its)),
        "paper": {"rho_initial": r0, "rho_final": r1, "iterations": n},
    }


def _transient(record: dict | None) -> dict | None:
    if record is None:
        return None
    its = record["iterations"]
    return {
        "kick_initial": record["kick_initial"],
        "kick_final": record["kick_final"],
        "kick_target": record["kick_target"],
        "met": bool(record["kick_final"] <= record["kick_target"]),
        "rho_final": record["rho_final"],
        "rho_max": record["rho_max"],
        "iterations": len(its),
        "finished": record["finished"],
        "certificate_min_eig": record.get("certificate_min_eig_final"),
        "seconds": float(sum(sum(it["seconds"].values()) for it in its)),
    }


def _simulation(meta: dict | None) -> dict | None:
    if meta is None:
        return None
    sim = dict(meta["simulation"])
    sec, est = sim["section_error"], sim["estimation_error"]
    sim["velocity_error"] = meta["velocity_error"]
    sim["saturation"] = meta.get("saturation")
    sim["requested_steps"] = meta.get("requested_steps", sim["steps"])
    sim["seconds"] = meta["seconds"]
    if sec and sec[0] > 0:
        sim["section_error_ratio"] = sec[-1] / sec[0]
        initial = sim.get("initial_estimation_error", est[0])
        sim["estimation_error_ratio"] = est[-1] / initial if initial > 0 else None
    sec_ratio, est_ratio = sim.get("section_error_ratio"), sim.get("estimation_error_ratio")
    sim["converged"] = bool(
        not sim["fell"] and sim["steps"] >= 100
        and sec_ratio is not None and est_ratio is not None
        and sec_ratio <= 1e-6 and est_ratio <= 1e-8
    )  # fmt: skip
    return sim


def build_summary(res: Results, timings: dict[str, float]) -> dict:
    g = res.gait
    robot = g.robot
    keys = ("speed", "cmt", "period", "step_length", "fixed_point_residual",
            "energy_balance_error", "peak_torque", "min_normal_force_per_weight",
            "peak_normal_force_per_weight", "max_friction_ratio")  # fmt: skip
    summary: dict = {
        "format": FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "folder": str(res.folder),
        "model": {
            "name": robot.desc.name,
            "summary": robot.desc.summary,
            "nq": robot.nq,
            "states": robot.n,
            "inputs": robot.m,
            "mass": robot.desc.total_mass,
            "outputs": int(robot.output(g.x_star).size) if robot.sensor_sets else 0,
        },
        "gait": {k: g.meta[k] for k in keys if k in g.meta},
    }
    if res.analysis is not None:
        a = res.analysis.meta
        summary["analysis"] = {
            "rho_A11": a["A11"]["spectral_radius"],
            "rho_A22": a["A22"]["spectral_radius"],
            "A21_relative_norm": a["A21_relative_norm"],
            "eig_union_error": a["eig_union_error"],
            "fd_check": a.get("fd_check", {}).get("relative_error"),
        }
    if res.design is not None:
        d = res.design.meta
        summary["controller"] = _design_part(d.get("controller"), "controller")
        summary["observer"] = _design_part(d.get("observer"), "observer")
        summary["transient"] = _transient(d.get("transient"))
        start = _transient(d.get("start"))
        if start is not None:
            summary["start"] = start | {"errors": d["start"]["errors"]}
        h2 = _transient(d.get("h2"))
        if h2 is not None:
            summary["h2"] = h2 | {"inputs": d["h2"]["inputs"], "norms": d["h2"].get("norms", {}),
                                  "norm": d["h2"].get("norm", "h2"),
                                  "candidate": d["h2"].get("candidate", 0),
                                  "candidates": d["h2"].get("candidates", [])}  # fmt: skip
        summary["separation"] = d.get("separation")
    summary["simulation"] = _simulation(None if res.simulation is None else res.simulation.meta)
    if res.robustness is not None and res.robustness.get("stale"):
        summary["robustness"] = {"stale": True}
    elif res.robustness is not None:
        study = res.robustness
        summary["robustness"] = {
            "settings": {
                k: study["settings"][k]
                for k in ("steps", "dt", "tol", "seed", "scenarios")
                if k in study["settings"]
            },
            "results": [
                {
                    k: row[k]
                    for k in (
                        "family",
                        "magnitude",
                        "walked",
                        "successes",
                        "errors",
                        "success_rate",
                        "wilson_95",
                        "median_failure_step",
                        "causes",
                    )
                }
                | {"falls_at_start": row.get("falls_at_start", 0)}
                for row in study["results"]
            ],
        }
    if res.sensors is not None and res.sensors.get("stale"):
        summary["sensors"] = {"stale": True}
    elif res.sensors is not None:
        study = res.sensors
        summary["sensors"] = {
            "settings": {k: study["settings"][k] for k in ("steps", "dt")},
            "candidates": study["candidates"],
            "walking": study["walking"],
            "smallest": [s["name"] for s in study["smallest"]],
            "rows": study["rows"],
        }
    summary["timings"] = timings
    summary["versions"] = versions()
    return summary


def render_beside(frames: WalkFrames, out: Path, title: str) -> Callable[[], int]:
    """Start rendering the walk's GIF in a process of its own (spawned, so it copies no
    state of this one): it takes about as long as every other figure together. Returns
    the wait for it, which renders here instead where no process could start."""
    pool: ProcessPoolExecutor | None = None
    future: Future[int] | None = None
    try:
        pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        future = pool.submit(animation.render_walk, frames, out, title=title)
    except Exception:  # no semaphores or shared memory, a daemonic caller, …
        future = None

    def wait() -> int:
        try:
            if future is not None:
                return future.result()
        except BrokenProcessPool:
            pass
        finally:
            if pool is not None:
                pool.shutdown()
        return render_walk(frames, out, title=title)

    return wait


def make_figures(res: Results, folder: Path, animate_steps: int = 6) -> list[str]:
    """Every figure the folder's stages allow; returns the file stems written."""
    robot = res.gait.robot
    sim = res.simulation
    if sim is None or "t" not in sim.arrays:
        return _figures(res, folder, None)
    a = sim.arrays
    keep = a["path_step"] < animate_steps
    frames = walk_frames(robot, a["path_t"][keep], a["path_x"][keep], a["path_step"][keep])
    gif = render_beside(frames, folder / "walk.gif", f"{robot.desc.name}: first steps of the walk")
    try:
        written = _figures(res, folder, gif)
    finally:  # the GIF's process ends with this call, whatever the other figures did
        gif()
    return written


def _figures(res: Results, folder: Path, gif: Callable[[], int] | None) -> list[str]:
    """make_figures' other figures (the GIF renders beside them where ``gif`` is given)."""
    robot = res.gait.robot
    written = []
    sim = res.simulation
    nominal = NominalOrbit.from_gait(res.gait)
    profile = orbit_profile(robot, ExactOrbit(res.gait.controller, nominal.orbit, None, None, None))
    mu = float(res.gait.meta.get("spec", {}).get("mu", 0.6))
    figures.save(figures.gait(profile, robot.coordinates, robot.desc.actuated, mu), folder, "gait")
    written.append("gait")
    if res.analysis is not None:
        blocks = {}
        final = res.design.arrays if res.design is not None else {}
        for name in ("A11", "A22"):
            blocks[name] = (res.analysis.arrays[name], final.get(name))
        figures.save(figures.eigenvalues(blocks), folder, "eigenvalues")
        written.append("eigenvalues")
    if res.design is not None:
        parts = {k: res.design.meta[k] for k in ("controller", "observer") if k in res.design.meta}
        if parts:
            figures.save(figures.design_history(parts), folder, "design_history")
            written.append("design_history")
    if sim is not None and gif is not None:
        a = sim.arrays
        fig = figures.estimation_errors(a["t"], a["x"], a["x_hat"], robot.coordinates)
        figures.save(fig, folder, "estimation_errors")
        written.append("estimation_errors")
        names = tuple(n for n in PORTRAITS if n in robot.coordinates) or robot.coordinates[:4]
        fig = figures.phase_portraits(
            a["path_x"], a["path_step"], res.gait.arrays["orbit_x"], robot.coordinates, names
        )
        figures.save(fig, folder, "phase_portraits")
        written.append("phase_portraits")
        written.append("walk")
    fresh = res.robustness is not None and not res.robustness.get("stale")
    if fresh and (folder / "robustness.png").is_file():
        written.append("robustness")  # drawn by the study itself
    fresh = res.sensors is not None and not res.sensors.get("stale")
    if fresh and (folder / "sensors.png").is_file():
        written.append("sensors")
    return written


CAPTIONS = {
    "estimation_errors": "Paper Fig. 1: estimation errors of the velocity components over the "
    "first steps (plant and observer simulated together from a {ve:.0%} velocity error).",
    "phase_portraits": "Paper Fig. 2: phase portraits over every step of the walk; the dashed "
    "black curve is the periodic orbit.",
    "eigenvalues": "Eigenvalues of A11 and A22 at (ξ0, η0) and after the design, against the "
    "unit circle (computed from the nonlinear model's variational equations).",
    "design_history": "True spectral radius after each design iteration (rejected trials ×), "
    "the acceptance targets (dashed) and the paper's results (★).",
    "gait": "The periodic gait on its exact orbit: coordinates against θ, torques and the "
    "stance foot's contact forces.",
    "walk": "Animation of the first steps of the closed-loop walk.",
    "robustness": "Robustness study: the share of perturbed walks that did not fall, per "
    "family and magnitude, with 95% Wilson intervals.",
    "sensors": "Sensor sets: the ρ(A22) each candidate's observer design reached against its "
    "number of channels; sets refused as undetectable are drawn at the top.",
}


def _fmt(value: object, digits: int = 4) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return html.escape(str(value))


def _table(rows: list[tuple], header: tuple | None = None) -> str:
    out = ["<table>"]
    if header:
        out.append("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>")
    for row in rows:
        out.append("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def render_html(summary: dict, folder: Path, written: list[str]) -> str:
    model, gait = summary["model"], summary["gait"]
    parts = [
        f"<h1>hybridstab report: {html.escape(model['name'])}</h1>",
        f"<p>{html.escape(model['summary'])}. {model['nq']} coordinates, {model['states']} "
        f"states, {model['inputs']} inputs, {model['outputs']} measured outputs. Created "
        f"{summary['created']}. Reproduces Hamed, Ames &amp; Gregg, ACC 2017 (the paper).</p>",
        "<h2>Gait (figures on the exact periodic orbit)</h2>",
        _table([(k.replace("_", " "), v) for k, v in gait.items()]),
    ]
    if "analysis" in summary:
        a = summary["analysis"]
        parts += [
            "<h2>Linearization at (ξ0, η0) and the separation principle</h2>",
            _table(
                [
                    ("ρ(A11) at ξ0", a["rho_A11"]),
                    ("ρ(A22) at η0", a["rho_A22"]),
                    ("‖A21‖/‖A‖", a["A21_relative_norm"]),
                    ("eig A vs eig A11 ∪ eig A22", a["eig_union_error"]),
                    (
                        "variational A vs finite differences of the map",
                        "not run (`hybridstab analyze` runs it)"
                        if a["fd_check"] is None
                        else a["fd_check"],
                    ),
                ]
            ),  # fmt: skip
        ]
    rows = []
    for name in ("controller", "observer"):
        p = summary.get(name)
        if p:
            s = p["paper"]
            paper = f"{s['rho_initial']} → {s['rho_final']} in {s['iterations']}"
            rows.append((
                name, p["method"], p["rho_initial"], p["rho_final"], p["iterations"],
                p["target"], p["met"], paper,
                p["transient_growth"], p["seconds"],
            ))  # fmt: skip
    if rows:
        parts += [
            "<h2>Design (iterative BMI / spectral steps, paper §V–VI)</h2>",
            _table(
                rows,
                (
                    "part",
                    "method",
                    "ρ initial",
                    "ρ final",
                    "iterations",
                    "target",
                    "met",
                    "paper",
                    "max‖Aᵏ‖",
                    "seconds",
                ),
            ),  # fmt: skip
        ]
        h2 = summary.get("h2")
        if h2:
            norms = h2["norms"]
            parts += [
                "<p>Controller H2 refinement (beyond the paper; its future work): κ = the "
                f"{'H∞' if h2.get('norm') == 'hinf' else 'H2'} norm of the step-to-step "
                "linearization from "
                f"{html.escape(', '.join(h2['inputs']))} to the section deviation and the "
                "stance foot's first-instant reaction of every step, shrunk with ρ(A11) kept "
                "≤ its target.</p>",
                _table(
                    [
                        ("κ initial", h2["kick_initial"]),
                        ("κ final", h2["kick_final"]),
                        ("iterations", h2["iterations"]),
                        ("ρ(A11) final", h2["rho_final"]),
                        ("H2 final", norms.get("h2")),
                        ("H∞ final (ground)", norms.get("hinf")),
                        ("section H2 final", norms.get("section")),
                        ("max‖A11ᵏ‖ final", norms.get("transient_growth")),
                        ("seconds", h2["seconds"]),
                    ]
                ),
            ]
            if h2["candidates"]:
                starts = "; ".join(
                    f"{c['seed']}: " + (c["skipped"] if "skipped" in c else
                                        f"κ {c['kick_initial']:.4g} → {c['kick_final']:.4g}")
                    for c in h2["candidates"]
                )  # fmt: skip
                parts.append(
                    f"<p>Starts (0: the designed controller; s ≥ 1: a spectral design from ξ0 + "
                    f"{H2_START_SCALE} N(0, 1), seed s): {html.escape(starts)}; kept: start "
                    f"{h2['candidate']}.</p>"
                )
        st = summary.get("start")
        if st:
            parts += [
                "<p>Controller start refinement (beyond the paper): κ = the first torque's "
                "contact excess over random velocity estimation errors (t = 0⁺, before any "
                "observer gain acts), shrunk with ρ(A11) kept ≤ its target.</p>",
                _table(
                    [
                        ("κ initial", st["kick_initial"]),
                        ("κ final", st["kick_final"]),
                        ("iterations", st["iterations"]),
                        ("ρ(A11) final", st["rho_final"]),
                        ("ρ(A11) bound", st["rho_max"]),
                        ("seconds", st["seconds"]),
                    ]
                ),
            ]
        tr = summary.get("transient")
        if tr:
            parts += [
                "<p>Observer transient (beyond the paper): the kick κ = ‖G K E‖_F (the "
                "plant's first-order deviations at the next sections, over the refinement's "
                "horizon of steps of the designed controller, per post-impact velocity error, "
                "E in proportion to the orbit's velocities), shrunk with ρ(A22) kept ≤ its "
                "target.</p>",
                _table(
                    [("κ initial", tr["kick_initial"]), ("κ final", tr["kick_final"]),
                     ("target κ", tr["kick_target"]), ("met", tr["met"]),
                     ("iterations", tr["iterations"]), ("ρ(A22) final", tr["rho_final"]),
                     ("ρ(A22) bound", tr["rho_max"]), ("seconds", tr["seconds"])]
                ),
            ]  # fmt: skip
        sep = summary.get("separation")
        if sep:
            parts.append(
                f"<p>Separation at the final (ξ, η): ‖A21‖/‖A‖ = {_fmt(sep['A21_relative_norm'])}, "
                f"eig error {_fmt(sep['eig_union_error'])}, ρ(A) = {_fmt(sep['rho_A'])}.</p>"
            )
    sim = summary.get("simulation")
    if sim:
        sec, est = sim["section_error"], sim["estimation_error"]
        verdict = (f"fell: {html.escape(sim['fall'])}" if sim["fell"]
                   else f"walked {sim['steps']} steps without falling")  # fmt: skip
        parts += [
            "<h2>Closed-loop walk with the observer</h2>",
            f"<p>{sim['requested_steps']} steps requested from a {sim['velocity_error']:.0%} "
            f"velocity-estimation error, {_saturation_words(sim.get('saturation'))}; "
            f"{verdict}.</p>",
            _table(
                [
                    ("section error ‖x[k] − x*‖, step 1", sec[0] if sec else None),
                    (f"section error, step {len(sec)}", sec[-1] if sec else None),
                    ("estimation error ‖e(0)‖, initial", sim.get("initial_estimation_error")),
                    ("estimation error ‖e[k]‖, step 1", est[0] if est else None),
                    (f"estimation error, step {len(est)}", est[-1] if est else None),
                    ("converged (100 steps, ≤ 1e-6 and ≤ 1e-8 of the first)", sim["converged"]),
                ]
            ),  # fmt: skip
        ]
    study = summary.get("robustness")
    if study and study.get("stale"):
        parts += [
            "<h2>Robustness</h2>",
            "<p>The folder's robustness.json was made for another "
            "gait or design; run <code>hybridstab robustness</code> again.</p>",
        ]
    elif study:
        st = study["settings"]
        parts += [
            "<h2>Robustness</h2>",
            f"<p>Monte-Carlo walks of {st['steps']} steps from perturbed starts (`hybridstab "
            f"robustness`, seed {st['seed']}, {_study_walk(st)}); success means "
            "no fall. Estimation magnitudes are multiples of the paper's 90% error norm.</p>",
            _table(
                [
                    (
                        f"{row['family']} {row['magnitude']:g}",
                        f"{row['successes']}/{row['walked']} walked"
                        + (
                            ""
                            if row["success_rate"] is None
                            else f" ({row['success_rate']:.0%}, 95% {row['wilson_95'][0]:.0%}–"
                            f"{row['wilson_95'][1]:.0%})"
                        )
                        + (
                            f"; falls: {', '.join(f'{k} {v}' for k, v in row['causes'].items())}"
                            if row["causes"]
                            else ""
                        )
                        + (
                            f" ({row['falls_at_start']} at t = 0⁺, from the first torque)"
                            if row.get("falls_at_start")
                            else ""
                        ),
                    )
                    for row in study["results"]
                ],
                header=("family, magnitude", "outcome"),
            ),  # fmt: skip
        ]
    sensors = summary.get("sensors")
    if sensors and sensors.get("stale"):
        parts += [
            "<h2>Sensor sets</h2>",
            "<p>The folder's sensors.json was made for another gait or design; run "
            "<code>hybridstab sensors</code> again.</p>",
        ]
    elif sensors:
        st = sensors["settings"]
        walk = f"RK4 dt {st['dt']:g} s" if st["dt"] else "DOP853 1e-12"
        parts += [
            "<h2>Sensor sets</h2>",
            f"<p>Each candidate set of IMUs (`hybridstab sensors`): a detectability test, the "
            f"observer design with those sensors alone, then the paper's walk of "
            f"{st['steps']} steps from its 90% velocity error ({walk}). "
            f"{sensors['walking']} of {sensors['candidates']} walk; the smallest: "
            f"{html.escape(', '.join(sensors['smallest']) or 'none')}.</p>",
            _table(
                [
                    (
                        row["name"],
                        f"{row['imus']} IMU, {row['size']} channels",
                        _sensor_outcome(row),
                    )
                    for row in sensors["rows"]
                ],
                header=("set", "sensors", "outcome"),
            ),  # fmt: skip
        ]
    ve = sim["velocity_error"] if sim else 0.9
    for stem in written:
        mime, ext = ("image/gif", "gif") if stem == "walk" else ("image/png", "png")
        data = base64.b64encode((folder / f"{stem}.{ext}").read_bytes()).decode()
        caption = html.escape(CAPTIONS[stem].format(ve=ve))
        parts.append(
            f'<figure id="{stem}"><img class="figure" alt="{stem}" '
            f'src="data:{mime};base64,{data}"><figcaption>{caption}</figcaption></figure>'
        )
    parts += [
        "<h2>Timings (s)</h2>",
        _table([(k, v) for k, v in summary["timings"].items()]),
        "<h2>Versions</h2>",
        _table(list(summary["versions"].items())),
    ]
    body = "\n".join(parts)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>hybridstab report: {html.escape(model["name"])}</title>
<style>
body {{ font-family: sans-serif; max-width: 1100px; margin: 2em auto; line-height: 1.4; }}
table {{ border-collapse: collapse; margin: 0.5em 0; }}
td, th {{ border: 1px solid #ccc; padding: 2px 8px; text-align: left; }}
figure {{ margin: 1.5em 0; }} img.figure {{ max-width: 100%; }}
figcaption {{ color: #444; font-size: 0.9em; }}
</style></head>
<body data-figures-expected="{len(written)}">
{body}
<script>
window.addEventListener("load", function () {{
  var imgs = document.querySelectorAll("img.figure"), ok = 0;
  imgs.forEach(function (im) {{ if (im.complete && im.naturalWidth > 0) ok++; }});
  document.body.setAttribute("data-figures-loaded", String(ok));
}});
</script>
</body></html>
"""


def write_report(folder: Path, timings: dict[str, float], animate_steps: int = 6) -> dict:
    """Figures, ``summary.json`` and ``report.html`` for ``folder``; returns the summary."""
    folder = Path(folder)
    res = Results.load(folder)
    written = make_figures(res, folder, animate_steps)
    summary = build_summary(res, timings)
    summary["figures"] = [f"{s}.gif" if s == "walk" else f"{s}.png" for s in written]
    atomic_write(
        folder / "summary.json",
        lambda tmp: Path(tmp).write_text(json.dumps(summary, indent=2, default=_json) + "\n"),
    )
    page = render_html(summary, folder, written)
    atomic_write(folder / "report.html", lambda tmp: Path(tmp).write_text(page))
    return summary


def _json(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-serializable: {type(value).__name__}")


def _sensor_outcome(row: Mapping) -> str:
    """What became of one candidate set, in words."""
    if row["status"] == "refused":
        return f"refused: {row.get('reason')}"
    if row["status"] == "error":
        return f"error: {row.get('error')}"
    rho = row.get("rho_final")
    text = f"ρ(A22) {_fmt(rho)} in {row.get('observer_iterations')} iterations"
    if not row.get("reached"):
        return text + ", target 0.0053 not reached"
    if row.get("walks"):
        return text + f"; walks {row.get('walk_steps')} steps"
    return text + f"; walk: {row.get('cause') or 'not converged'} after {row.get('walk_steps')}"


def _saturation_words(saturation: Mapping | float | None, steps: int | None = None) -> str:
    """A walk's input saturation (a margin and the steps it acts in, or a
    ``simulation.json`` record of both, or None), in words."""
    if isinstance(saturation, Mapping):
        record = saturation
        saturation, steps = record.get("margin"), record.get("steps")
    if not saturation:
        return "the input not clipped (the paper's loop)"
    when = "" if steps is None else f" in the first {steps} step{'s' * (steps != 1)}"
    return (f"the input clipped smoothly to the orbit's torques ± {saturation:g} × their peak"
            f"{when} (against the observer's peaking)")  # fmt: skip


def _study_walk(settings: Mapping) -> str:
    """How a study's walks were integrated, in words."""
    clip = _saturation_words(settings.get("saturation"), settings.get("saturated_steps"))
    if settings.get("dt"):
        return f"compiled RK4 steps of {1000 * settings['dt']:g} ms, {clip}"
    return f"DOP853 at tolerance {settings['tol']:g}, {clip}"
