"""The controller's H2 refinement: the step-to-step map's inputs and outputs, and its design.

The ground-height column B of the step-to-step map and the first-instant reaction R are
checked against the nonlinear loop (a walk onto a raised foothold; the reaction at a
perturbed post-impact state), their ξ-sensitivities against central differences, the
truncated H2 responses' derivative against differences of the recursion, and the CLI
part end to end. RABBIT's controller family is degenerate (every H gives its loop the
same flow), so all of it runs on the humanoid.
"""

import json
import shutil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from threadpoolctl import threadpool_limits

from hybridstab.cli import main
from hybridstab.control import NominalOrbit, default_gain, selector, unvec, vec
from hybridstab.control.start import reaction_jacobian
from hybridstab.control.walk import walk
from hybridstab.design import OrbitLinearization, runs, stabilize
from hybridstab.design.bmi import transient_growth
from hybridstab.design.kick import PeakNorm
from hybridstab.design.runs import DesignPlan, DesignRun
from hybridstab.design.sensitivity import PassError
from hybridstab.design.stabilize import (
    DECOUPLING_GROWTH,
    design_controller,
    design_controller_h2,
    h2_inputs,
    h2_norm,
    h2_responses,
    hinf_responses,
)
from hybridstab.gait.files import REFERENCE_DIR, reference_gait


@pytest.fixture(scope="module")
def humanoid():
    nominal = NominalOrbit.from_gait(reference_gait("humanoid3d"))
    lin = OrbitLinearization(nominal)
    rng = np.random.default_rng(7)
    H = selector(nominal.robot) + 0.05 * rng.normal(size=selector(nominal.robot).shape)
    return nominal, lin, H


def test_the_ground_column_predicts_a_walk_onto_a_raised_foothold(humanoid):
    """A first step onto a foothold ±h above the stance foot: the pre-impact state moves by
    v h (v = F / ṡ) and the next section's deviation is B h, to O(h²): the central
    difference of two walks matches v and B to 1e-5 relative."""
    nominal, lin, _ = humanoid
    H, gain = selector(nominal.robot), default_gain(nominal)
    v = lin.ground_input()
    B = lin.controller(H, sensitivities=False, inputs=v[:, None]).B[:, 0]
    h = 1e-5
    sections = []
    for sign in (1, -1):
        ground = np.array([sign * h, 0.0])
        w = walk(nominal, H, gain, steps=2, velocity_error=0.0, ground=ground, keep=0)
        sections.append(np.asarray(w.section_x))
    first = (sections[0][0] - sections[1][0]) / (2 * h)
    second = lin.lift.T @ (sections[0][1] - sections[1][1]) / (2 * h)
    assert np.linalg.norm(first - v) <= 1e-5 * np.linalg.norm(v)
    assert np.linalg.norm(second - B) <= 1e-5 * np.linalg.norm(B)


def test_the_input_columns_have_exact_sensitivities(humanoid):
    """∂B/∂ξ from the controller's passes against central differences of B in ξ."""
    nominal, lin, H = humanoid
    V = h2_inputs(lin, ("ground", "state"))
    exact = lin.controller(H, inputs=V)
    assert exact.B.shape == (17, 18) and exact.dB.shape == (54, 17, 18)
    # The state columns are A11 itself, scaled: B = A11 · 0.01 there.
    np.testing.assert_allclose(exact.B[:, 1:], 0.01 * exact.A11, rtol=1e-9, atol=1e-12)
    fine = OrbitLinearization(nominal, tol=1e-12)
    p = vec(H)
    for r in (3, 40):
        step = np.zeros(p.size)
        step[r] = 1e-4
        up, down = (fine.controller(unvec(p + s * step, nominal.m), False, V).B for s in (1, -1))
        fd = (up - down) / 2e-4
        assert np.abs(fd - exact.dB[r]).max() <= 1e-6 * np.abs(exact.dB[r]).max()


def test_the_first_reaction_matches_the_nonlinear_loop(humanoid):
    """R δx⁻ is the first-order change of the stance foot's reaction (per weight) at the
    first instant after the impact Δ(x* + δx⁻) of the loop at ξ; ∂R/∂ξ matches central
    differences."""
    nominal, lin, H = humanoid
    robot, nq = nominal.robot, nominal.robot.nq
    loop = lin._loops(H)[0]
    R, dR = lin.first_reaction(H)
    weight = robot.desc.total_mass * robot.desc.gravity
    d = np.random.default_rng(1).normal(size=robot.n)

    def reaction(x_minus: np.ndarray) -> np.ndarray:
        x = loop.Delta(x_minus)
        qdd = loop.feedback(x)[0][nq:]
        return np.asarray(reaction_jacobian(robot)(x[:nq], x[nq:], qdd)[0]).ravel() / weight

    eps = 1e-6
    fd = (reaction(nominal.x_star + eps * d) - reaction(nominal.x_star - eps * d)) / (2 * eps)
    assert np.linalg.norm(fd - R @ d) <= 1e-6 * np.linalg.norm(R @ d)
    p = vec(H)
    for r in (5, 33):
        step = np.zeros(p.size)
        step[r] = 1e-6
        up, down = (lin.first_reaction(unvec(p + s * step, nominal.m), False)[0] for s in (1, -1))
        assert np.abs((up - down) / 2e-6 - dR[r]).max() <= 1e-6 * np.abs(dR[r]).max()


def _family(rng, inputs: int, rho: float | None = None):
    """A random system (A, B, F, C) of 4 states and 3 outputs (A scaled to ρ(A) = ``rho``
    where given) and one direction of each, (dA, dB, dF, dC), each with a leading axis 1."""
    n, o = 4, 3
    A = rng.normal(size=(n, n))
    A *= 0.5 if rho is None else rho / np.abs(np.linalg.eigvals(A)).max()
    system = (A, rng.normal(size=(n, inputs)), rng.normal(size=(o, inputs)),
              rng.normal(size=(o, n)))  # fmt: skip
    return system, tuple(rng.normal(size=(1, *m.shape)) for m in system)


def _check_derivative(responses, system, directions, *args) -> np.ndarray:
    """k of ``responses(*system, *args)``, its ∂k along ``directions`` checked against
    central differences of k."""
    k, dk = responses(*system, *args, *directions)
    up, down = (responses(*(m + t * d[0] for m, d in zip(system, directions, strict=True)),
                          *args)[0] for t in (1e-6, -1e-6))  # fmt: skip
    fd = (up - down) / 2e-6
    np.testing.assert_allclose(dk[0], fd, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(fd).max()))
    return k


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 6))
def test_the_h2_responses_derivative_is_the_recursions(seed, horizon):
    """k and ∂k of :func:`h2_responses` for a random affine family A + t dA, B + t dB, …:
    ∂k/∂t by central differences of k, and ‖k‖² the truncated H2 sum itself."""
    system, directions = _family(np.random.default_rng(seed), inputs=2)
    k = _check_derivative(h2_responses, system, directions, horizon)
    A, B, F, C = system
    total = np.sum(F**2)
    P = B
    for j in range(horizon + 1):
        total += np.sum(P**2) + (np.sum((C @ P) ** 2) if j < horizon else 0.0)
        P = A @ P
    assert k @ k == pytest.approx(total, rel=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_the_hinf_responses_are_the_transfer_function_with_its_derivative(seed):
    """hinf_responses of a random stable family: ∂k/∂t by central differences; by Parseval
    the mean of ‖G‖² over the frequencies (trapezoid on [0, π]) is the H2 norm squared of
    h2_responses at a long horizon; a cosine input at the peak's frequency drives steady
    outputs of the peak's amplitude."""
    system, directions = _family(np.random.default_rng(seed), inputs=1, rho=0.7)
    frequencies = 4097
    k = _check_derivative(hinf_responses, system, directions, frequencies)
    A, B, F, C = system
    n = len(A)
    power = np.einsum("fa,fa->f", *(k.reshape(frequencies, -1),) * 2)
    mean = (power.sum() - (power[0] + power[-1]) / 2) / (frequencies - 1)
    h2 = h2_responses(A, B, F, C, 400)[0]
    assert mean == pytest.approx(h2 @ h2, rel=1e-6)
    norm = PeakNorm(frequencies)
    peak = int(np.argmax(power))
    theta = np.pi * peak / (frequencies - 1)
    x, outputs = np.zeros(n), []
    for step in range(600):  # w_k = cos(θ k): the steady outputs are Re(G e^{iθk})
        w = np.cos(theta * step)
        outputs.append(np.r_[x, C @ x + F[:, 0] * w])
        x = A @ x + B[:, 0] * w
    late = np.arange(400, 600)
    basis = np.column_stack((np.cos(theta * late), -np.sin(theta * late)))
    G = np.linalg.lstsq(basis, np.array(outputs[400:]), rcond=None)[0]  # rows Re G, Im G
    assert np.linalg.norm(G) == pytest.approx(norm(k), rel=1e-4)  # lstsq near θ = 0, π


def test_design_cli_refines_the_h2_norm_and_keeps_it_in_the_design(tmp_path, capsys):
    """``hybridstab design --h2``: design.json's ``h2`` after the controller, κ below its
    start, ρ(A11) ≤ 0.76 by the true Jacobian in design.npz, its norms those of the final
    ξ; a bad --h2-inputs is one line; an unfinished refinement resumes only with its own
    inputs; a fresh controller design drops it."""
    folder = tmp_path / "humanoid3d"
    shutil.copytree(REFERENCE_DIR / "humanoid3d", folder)
    one = ("--h2-norm", "h2", "--h2-starts", "1")
    # The controller to its target first (how many iterations depends on the CPU's rounding).
    assert main(["design", str(folder), "--no-observer", "--no-h2"]) == 0
    args = ["design", str(folder), "--no-observer", "--h2", *one, "--resume", "--max-iter", "4"]
    assert main(args) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "h2         κ (H2 of ground → section and first reaction)" in out
    record = json.loads((folder / "design.json").read_text())
    h2 = record["h2"]
    assert h2["method"] == "h2" and h2["inputs"] == ["ground"] and len(h2["iterations"]) == 4
    assert h2["kick_final"] < 0.9 * h2["kick_initial"] and h2["rho_final"] <= 0.76
    nominal = NominalOrbit.from_gait(reference_gait("humanoid3d"))
    lin = OrbitLinearization(nominal)
    H = unvec(np.array(h2["state"]["p"]), nominal.m)
    assert h2_norm(lin, H) == pytest.approx(h2["kick_final"], rel=1e-8)
    assert h2["norms"]["h2"] == pytest.approx(h2["kick_final"], rel=1e-12)
    assert 0 < h2["norms"]["section"] < h2["norms"]["h2"]
    with np.load(folder / "design.npz") as d:
        np.testing.assert_array_equal(d["xi"], h2["state"]["p"])
        assert np.abs(np.linalg.eigvals(d["A11"])).max() == pytest.approx(h2["rho_final"])
        assert transient_growth(d["A11"]) == pytest.approx(h2["norms"]["transient_growth"])
    # The start refinement after it refines its ξ, and the report shows both.
    with_start = ["design", str(folder), "--no-observer", "--h2", *one, "--start", "--resume",
                  "--max-iter", "1"]  # fmt: skip
    assert main(with_start) == 0, capsys.readouterr().err
    both = json.loads((folder / "design.json").read_text())
    assert both["h2"] == h2 and both["start"]["kick_final"] <= both["start"]["kick_initial"]
    with np.load(folder / "design.npz") as d:
        np.testing.assert_array_equal(d["xi"], both["start"]["state"]["p"])
    nominal_start = unvec(np.array(both["start"]["state"]["p"]), nominal.m)
    assert np.abs(nominal_start - H).max() <= 0.15 + 1e-12  # one step from h2's ξ (radius 0.15)
    assert main(["report", str(folder)]) == 0, capsys.readouterr().err
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["h2"]["inputs"] == ["ground"] and summary["h2"]["iterations"] == 4
    assert "Controller H2 refinement" in (folder / "report.html").read_text()
    capsys.readouterr()
    assert main(["design", str(folder), "--h2", "--h2-inputs", "ground,wind"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expected distinct ones of ground, state, got ground,wind" in err[0]
    record = json.loads((folder / "design.json").read_text())
    h2 = record["h2"]
    h2["finished"] = ""
    (folder / "design.json").write_text(json.dumps(record))
    resume = ["design", str(folder), "--no-observer", "--h2", *one, "--resume"]
    assert main([*resume, "--h2-inputs", "ground,state"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the unfinished refinement is of ground, asked ground,state" in err[0]
    assert main(["design", str(folder), "--no-observer", "--no-h2", "--max-iter", "1"]) == 0
    assert "dropping the finished h2 refinement" not in capsys.readouterr().err  # unfinished
    assert "h2" not in json.loads((folder / "design.json").read_text())
    assert main(["design", str(folder), "--no-controller", "--no-observer", "--h2"]) == 2
    assert "--h2 and --start refine the controller's design" in capsys.readouterr().err


def test_design_cli_refines_the_hinf_norm_and_refuses_what_it_cannot(tmp_path, capsys):
    """``design --h2 --h2-norm hinf``: κ is the H∞ norm of the final ξ (its norms carry the
    H2 one beside it), the line says H∞; hinf with the state input is one line; an
    unfinished H∞ refinement resumes only as one."""
    folder = tmp_path / "humanoid3d"
    shutil.copytree(REFERENCE_DIR / "humanoid3d", folder)
    assert main(["design", str(folder), "--no-observer", "--no-h2"]) == 0
    args = ["design", str(folder), "--no-observer", "--h2", "--h2-norm", "hinf", "--h2-starts",
            "1", "--resume", "--max-iter", "4"]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    assert "h2         κ (H∞ of ground → section and first reaction)" in capsys.readouterr().out
    record = json.loads((folder / "design.json").read_text())
    h2 = record["h2"]
    assert h2["norm"] == "hinf" and len(h2["iterations"]) == 4
    assert h2["kick_final"] < h2["kick_initial"] and h2["rho_final"] <= 0.76
    lin = OrbitLinearization(NominalOrbit.from_gait(reference_gait("humanoid3d")))
    H = unvec(np.array(h2["state"]["p"]), lin.nominal.m)
    assert h2_norm(lin, H, norm="hinf") == pytest.approx(h2["kick_final"], rel=1e-8)
    assert h2["norms"]["hinf"] == pytest.approx(h2["kick_final"], rel=1e-12)
    assert h2["norms"]["h2"] == pytest.approx(h2_norm(lin, H), rel=1e-8)
    H0 = unvec(np.array(record["controller"]["state"]["p"]), lin.nominal.m)
    start = lin.nominal.check_decoupling(H0, count=51)
    assert lin.nominal.check_decoupling(H, count=51) <= DECOUPLING_GROWTH * start
    bad = ["design", str(folder), "--h2", "--h2-norm", "hinf", "--h2-inputs", "ground,state"]
    assert main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--h2-norm: hinf takes the one input ground" in err[0]
    h2["finished"] = ""
    (folder / "design.json").write_text(json.dumps(record))
    asked_h2 = ["design", str(folder), "--no-observer", "--h2", "--h2-norm", "h2", "--resume"]
    assert main(asked_h2) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the unfinished refinement is of hinf, asked h2" in err[0]
    assert main(["design", str(folder), "--no-observer", "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "h2.starts: the unfinished refinement has 1 start, asked 4" in err[0]
    assert json.loads((folder / "design.json").read_text())["h2"]["frequencies"] == 129
    assert DesignPlan().key()["h2_norm"] == "hinf" and DesignPlan().key()["h2_starts"] == 4
    assert not {"h2_norm", "h2_starts"} & set(DesignPlan(h2_norm="h2", h2_starts=1).key())


def test_the_refinement_holds_the_decoupling_matrix_near_its_start(humanoid, monkeypatch):
    """The refinement's admissible ξ are those whose decoupling matrix's condition number
    along the orbit stays within DECOUPLING_GROWTH of its start's (and the absolute limit)."""
    nominal, lin, _ = humanoid
    H0 = unvec(design_controller(lin, selector(nominal.robot), method="spectral").p, nominal.m)
    start = nominal.check_decoupling(H0, count=51)
    limits = []
    real = stabilize.decoupling_check
    monkeypatch.setattr(stabilize, "decoupling_check",
                        lambda nom, limit: limits.append(limit) or real(nom, limit))  # fmt: skip
    for absolute in (2e3, 1.05 * start):
        design_controller_h2(lin, H0, norm="hinf", max_iter=0, decoupling_limit=absolute)
    design_controller_h2(lin, H0, norm="hinf", max_iter=0, decoupling_reference=0.5 * start)
    assert limits == [pytest.approx(DECOUPLING_GROWTH * start), 1.05 * start,
                      pytest.approx(DECOUPLING_GROWTH * 0.5 * start)]  # fmt: skip
    assert real(nominal, limits[0])(vec(H0)) == ""  # the start itself stays admissible


def test_the_h2_plan_keeps_the_other_plans_fingerprints():
    """A plan without the H2 refinement has the key it had before the refinement existed;
    with it, the key names its inputs; bad inputs and starts are refused."""
    fields = {"h2", "h2_inputs", "max_iter_h2", "h2_norm", "h2_starts"}
    assert not fields & set(DesignPlan(h2=False).key())
    key = DesignPlan(h2_inputs=("ground", "state"), h2_norm="h2").key()
    assert key["h2"] and key["h2_inputs"] == ["ground", "state"] and key["max_iter_h2"] == 8
    for bad in ((), ("ground", "ground"), ("wind",)):
        with pytest.raises(ValueError, match="h2_inputs"):
            DesignPlan(h2_inputs=bad)  # type: ignore[arg-type]
    for starts in (0, 33):
        with pytest.raises(ValueError, match="h2_starts"):
            DesignPlan(h2_starts=starts)


def test_the_radius_step_moves_from_just_below_the_bound():
    """With ρ(A) above 0.97 ρ_max (a stable design next to its bound), the smooth-radius
    step keeps A's own smooth radius as its bound: it still lowers κ's model, and the
    model's smooth radius does not rise."""
    from hybridstab.design.bmi import smooth_radius
    from hybridstab.design.kick import KickModel, RadiusStep

    rng = np.random.default_rng(0)
    A = np.diag([0.755, 0.3, -0.2])
    dA = 0.01 * rng.normal(size=(4, 3, 3))  # too small to reach 0.97 ρ_max in the region
    k, dk = 1e3 * rng.normal(size=6), 1e3 * rng.normal(size=(4, 6))
    model = KickModel(np.zeros(4), float(np.linalg.norm(k)), 0.755, A, dA, np.ones(4),
                      np.eye(4), k, dk)  # fmt: skip
    proposal = RadiusStep(0.76)(model, 0.2, [])
    assert proposal.status == "optimal"  # SLSQP converged (κ² scaled to its start)
    assert proposal.size > 0 and proposal.predicted < model.value
    radius_of = smooth_radius(A, dA)
    assert radius_of(proposal.dc)[0] <= radius_of(np.zeros(4))[0] + 1e-6


def test_several_starts_keep_the_least_kick_and_a_killed_run_resumes_to_the_same(tmp_path):
    """``design_h2(starts=3)``: start 0 refines the designed controller, starts 1 and 2
    spectral designs from perturbed ξ0 (one that misses ρ(A11) ≤ 0.76 is skipped); the
    record keeps the least verified κ, and its ξ is design.npz's. A run killed inside
    start 1 resumes to the uninterrupted run's record, without redoing start 0."""
    folder = tmp_path / "whole"
    shutil.copytree(REFERENCE_DIR / "humanoid3d", folder)
    with threadpool_limits(limits=1):
        run = DesignRun.open(folder)
        run.design("controller")
        shutil.copytree(folder, tmp_path / "killed")
        options = {"norm": "hinf", "max_iter": 1, "starts": 3, "max_iter_controller": 5}
        whole = run.design_h2(**options)
        calls = []

        def kill(it):
            calls.append(it)
            if len(calls) == 2:  # start 1's first iteration, checkpointed
                raise KeyboardInterrupt

        killed = DesignRun.open(tmp_path / "killed")
        with pytest.raises(KeyboardInterrupt):
            killed.design_h2(progress=kill, **options)
        saved = json.loads((tmp_path / "killed" / "design.json").read_text())["h2"]
        assert not saved["finished"] and saved["current"]["seed"] == 1
        assert [c["seed"] for c in saved["candidates"]] == [0]
        notes: list[str] = []
        resumed = DesignRun.open(tmp_path / "killed", resume=True, notify=notes.append)
        again = resumed.design_h2(progress=calls.append, **options)
    assert not any("start 0" in n or "start 1" in n for n in notes)  # neither redone
    assert [c["seed"] for c in whole["candidates"]] == [0, 1, 2]
    kept = [c for c in whole["candidates"] if "skipped" not in c]
    assert whole["kick_final"] == min(c["kick_final"] for c in kept)
    assert whole["candidates"][whole["candidate"]]["kick_final"] == whole["kick_final"]
    assert all("state" not in c for c in whole["candidates"]) and "current" not in whole
    def timeless(record: dict) -> dict:  # the same but for the iterations' wall times
        return json.loads(json.dumps(record).replace('"seconds"', '"_"'), object_hook=lambda d: {
            k: v for k, v in d.items() if k != "_"})  # fmt: skip

    assert timeless(again) == timeless(whole)
    lin = OrbitLinearization(NominalOrbit.from_gait(reference_gait("humanoid3d")))
    H = unvec(np.array(whole["state"]["p"]), lin.nominal.m)
    assert h2_norm(lin, H, norm="hinf") == pytest.approx(whole["kick_final"], rel=1e-8)
    with np.load(folder / "design.npz") as d:
        np.testing.assert_array_equal(d["xi"], whole["state"]["p"])


def test_a_start_worse_conditioned_than_the_designed_controller_is_skipped(tmp_path, monkeypatch):
    """A further start whose decoupling matrix is worse conditioned than DECOUPLING_GROWTH ×
    the designed controller's, or whose controller design fails, is skipped, said so in the
    record; the designed one is kept."""
    folder = tmp_path / "humanoid3d"
    shutil.copytree(REFERENCE_DIR / "humanoid3d", folder)
    with threadpool_limits(limits=1):
        run = DesignRun.open(folder)
        run.design("controller")
        monkeypatch.setattr(runs, "DECOUPLING_GROWTH", 0.5)  # no other start passes
        record = run.design_h2(norm="hinf", max_iter=0, starts=2, max_iter_controller=5)
    skipped = record["candidates"][1]
    assert skipped["seed"] == 1 and "the decoupling matrix" in skipped["skipped"]
    assert "(0.5 × the designed controller's" in skipped["skipped"]
    assert record["candidate"] == 0
    assert record["state"]["p"] == run.record["controller"]["state"]["p"]
    # A start whose controller design fails, or that is singular from the start, is skipped.
    def failing(*args, **kwargs):
        raise PassError("the adjoint pass failed")

    monkeypatch.setattr(runs, "design_controller", failing)
    monkeypatch.setattr(runs, "perturbed_selector", lambda H0, seed: H0 if seed == 1 else 0 * H0)
    with threadpool_limits(limits=1):
        record = run.design_h2(norm="hinf", max_iter=0, starts=3, max_iter_controller=5)
    assert record["candidates"][1]["skipped"] == "controller design failed: the adjoint pass failed"
    assert "decoupling matrix L_g L_f z is singular" in record["candidates"][2]["skipped"]
    assert record["candidate"] == 0
