"""A design run folder: the gait, design.json and design.npz, checkpointed every iteration.

``design.json`` (format ``hybridstab-design/1``) holds ``model``, ``omega`` (of η0) and one
object per part, ``controller`` and ``observer``, each with ``method``, ``rho_initial``,
``rho_final``, ``finished`` (why it stopped; empty while running), ``iterations`` (one
record per iteration: ``rho`` (true, after the iteration), ``rho_trial``,
``rho_predicted`` (Taylor model), ``accepted``, ``step_norm``, ``radius``, ``gamma``,
``weight``, ``solver_status``, ``dominant`` eigenvalues as [re, im],
``certificate_min_eig``, ``transient_growth`` (max ‖Aᵏ‖ over 50 steps, for stable
steps), ``seconds`` by part, ``note``) and ``state`` (what ``--resume``
continues from). An optional third part, ``transient``, refines the designed observer's
first-step kick κ (``stabilize.design_observer_transient``): ``kick_initial``,
``kick_final``, ``kick_target``, ``rho_max``, ``rho_final`` (ρ(A22) at its η),
``finished``, ``iterations`` (``kick``, ``kick_trial``, ``kick_predicted``, ``rho``,
``rho_trial``, ``accepted``, ``step_norm``, ``radius``, ``solver_status``, ``seconds``,
``note``, ``trials``) and ``state``; when present, its η is the design's. After the parts,
``separation`` holds the augmented-Jacobian check at the final (ξ, η). ``design.npz``
holds ``xi`` (vec H), ``eta`` ((vec L0, ε)), for each
finished part the true Jacobian at its final parameters (``A11``, ``A22``) and, if
stable, its Lyapunov matrix ``W_controller`` / ``W_observer`` (seed eq. 27, see
``bmi.certificate``). Both files are replaced atomically; nothing is unpickled.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from ..control.constraints import NominalOrbit, selector, unvec, vec
from ..control.observer import default_gain
from ..gait.files import GaitFileError, load_gait, write_results
from .analysis import augmented_jacobian
from .bmi import DesignState, certificate, spectral_radius
from .sensitivity import OrbitLinearization
from .stabilize import (
    OBSERVER_TARGET,
    design_controller,
    design_observer,
    design_observer_transient,
    observer_gain,
)

FORMAT = "hybridstab-design/1"


class DesignFileError(ValueError):
    """design.json is missing, malformed or from another run (one line, names the field)."""


class DesignRun:
    """The design of one gait folder (see the module docstring)."""

    def __init__(
        self, folder: Path, nominal: NominalOrbit, record: dict, method: str, resume: bool
    ) -> None:
        self.folder = folder
        self.nominal = nominal
        self.record = record
        self.method = method
        self.resume = resume
        self.lin = OrbitLinearization(nominal)
        # Final Jacobians and certificates by array name, kept from an earlier design.npz.
        self._arrays: dict[str, np.ndarray] = {}
        npz = folder / "design.npz"
        if ("controller" in record or "observer" in record) and npz.is_file():
            try:
                with np.load(npz, allow_pickle=False) as data:
                    self._arrays = {k: data[k] for k in data.files if k not in ("xi", "eta")}
            except (OSError, ValueError, zipfile.BadZipFile) as exc:
                raise DesignFileError(f"{npz}: not a readable NPZ file ({exc})") from None

    @classmethod
    def open(
        cls,
        folder: Path,
        *,
        sensors: str | None = None,
        resume: bool = False,
        omega: float = 20.0,
        method: str = "bmi",
    ) -> DesignRun:
        """A run on ``folder``. With ``resume`` the unfinished parts of design.json continue
        (with the same ω and method); without, the parts designed now start afresh and the
        other part of an existing design.json (same model and ω) is kept."""
        folder = Path(folder)
        gait = load_gait(folder)
        if sensors is not None and sensors not in gait.robot.sensor_sets:
            raise GaitFileError(f"sensors: {gait.robot.desc.name} has no sensor set {sensors!r}")
        record = {"format": FORMAT, "model": gait.robot.desc.name, "omega": omega}
        path = folder / "design.json"
        saved = None
        if path.is_file():
            try:
                saved = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise DesignFileError(f"{path}: not valid JSON ({exc})") from None
            if not isinstance(saved, dict) or saved.get("format") != FORMAT:
                raise DesignFileError(f"{path}: format: expected {FORMAT!r}")
            if saved.get("model") != record["model"]:
                raise DesignFileError(
                    f"{path}: model: {saved.get('model')!r} is not the gait's {record['model']!r}"
                )
            if saved.get("omega") != omega:
                if resume:
                    raise DesignFileError(
                        f"{path}: omega: saved {saved.get('omega')}, asked {omega}"
                    )
                saved = None  # another η0: nothing to keep
        elif resume:
            raise DesignFileError(f"{path}: no such file to resume from")
        if saved is not None:
            record = saved
        return cls(folder, NominalOrbit.from_gait(gait, sensors), record, method, resume)

    # -- parameters -------------------------------------------------------------------------
    def H(self) -> np.ndarray:
        part = self.record.get("controller")
        if part is None:
            return selector(self.nominal.robot)
        return unvec(np.array(part["state"]["p"]), self.nominal.m)

    def gain(self):
        part = self.record.get("transient") or self.record.get("observer")
        if part is None:
            return default_gain(self.nominal, omega=self.record["omega"])
        return observer_gain(np.array(part["state"]["p"]), self.nominal.robot.n)

    # -- running ----------------------------------------------------------------------------
    def design(
        self,
        part: str,
        max_iter: int | None = None,
        max_growth: float | None = None,
        progress=lambda it: None,
        method: str | None = None,
    ) -> dict:
        """Run (or continue) one part (with ``method``, default the run's); returns its
        record."""
        if part not in ("controller", "observer"):
            raise ValueError(f"part: expected 'controller' or 'observer', got {part!r}")
        if not self.resume:
            self.record.pop("transient", None)  # it refines this (ξ, η): no longer valid
        method = method or self.method
        saved = self.record.get(part) if self.resume else None
        if saved is not None and saved.get("method") != method:
            raise DesignFileError(
                f"{self.folder / 'design.json'}: {part}.method: saved {saved.get('method')!r}, "
                f"asked {method!r}"
            )
        if saved is not None and saved["finished"]:
            return saved
        resume = None if saved is None else DesignState.from_json(saved["state"])
        for stale in ("A11" if part == "controller" else "A22", f"W_{part}"):
            self._arrays.pop(stale, None)  # until this part finishes again
        options = {"method": method, "max_growth": max_growth}
        if max_iter is not None:
            options["max_iter"] = max_iter

        def checkpoint(state: DesignState) -> None:
            data = state.to_json()
            self.record[part] = {
                "method": method,
                "rho_initial": state.rho_initial,
                "rho_final": state.rho,
                "finished": state.finished,
                "iterations": data["iterations"],
                "state": data,
            }
            self.save()

        if part == "controller":
            state = design_controller(
                self.lin, selector(self.nominal.robot), resume=resume, checkpoint=checkpoint,
                progress=progress, **options,
            )  # fmt: skip
        else:
            state = design_observer(
                self.lin, default_gain(self.nominal, omega=self.record["omega"]),
                resume=resume, checkpoint=checkpoint, progress=progress, **options,
            )  # fmt: skip
        checkpoint(state)
        A = self._final_jacobian(part)
        W, margin = certificate(A)
        self._arrays["A11" if part == "controller" else "A22"] = A
        self._arrays.pop(f"W_{part}", None)
        if W is not None:
            self._arrays[f"W_{part}"] = W
        self.record[part]["certificate_min_eig_final"] = margin
        self.save()
        return self.record[part]

    def design_transient(
        self,
        target: float = 0.2,
        max_iter: int = 16,
        rho_max: float | None = None,
        progress=lambda it: None,
    ) -> dict:
        """Run (or continue) the observer's transient refinement from the designed (ξ, η);
        ``rho_max`` defaults to the observer design's target ρ(A22) ≤ 0.0053. Returns its
        record."""
        rho_max = OBSERVER_TARGET if rho_max is None else rho_max
        saved = self.record.get("transient") if self.resume else None
        if saved is not None and saved["finished"]:
            return saved
        if saved is None:
            self.record.pop("transient", None)
        resume = None if saved is None else DesignState.from_json(saved["state"])
        H, gain0 = self.H(), self.gain()

        def checkpoint(state: DesignState) -> None:
            data = state.to_json()
            self.record["transient"] = {
                "method": "kick",
                "kick_initial": state.rho_initial,
                "kick_final": state.rho,
                "kick_target": target,
                "rho_max": rho_max,
                "rho_final": data["iterations"][-1]["rho"] if data["iterations"] else None,
                "finished": state.finished,
                "iterations": data["iterations"],
                "state": data,
            }
            self.save()

        state = design_observer_transient(
            self.lin, H, gain0, rho_max=rho_max, target=target, max_iter=max_iter,
            resume=resume, checkpoint=checkpoint, progress=progress,
        )  # fmt: skip
        checkpoint(state)
        A = self.lin.observer(self.gain(), sensitivities=False).A22
        record = self.record["transient"]
        record["rho_final"] = spectral_radius(A)
        W, margin = certificate(A)
        self._arrays["A22"] = A
        self._arrays.pop("W_observer", None)
        if W is not None:
            self._arrays["W_observer"] = W
        record["certificate_min_eig_final"] = margin
        self.save()
        return record

    def _final_jacobian(self, part: str) -> np.ndarray:
        if part == "controller":
            return self.lin.controller(self.H(), sensitivities=False).A11
        return self.lin.observer(self.gain(), sensitivities=False).A22

    def separation_check(self) -> dict:
        aug = augmented_jacobian(self.nominal, self.H(), self.gain())
        self.record["separation"] = {
            "A21_relative_norm": aug.A21_relative_norm,
            "eig_union_error": aug.eig_union_error,
            "rho_A": spectral_radius(aug.A),
            "seconds": aug.seconds,
        }
        self.save()
        return self.record["separation"]

    def save(self) -> None:
        arrays = {"xi": vec(self.H()), "eta": self.gain().eta}
        arrays |= self._arrays
        write_results(self.folder, "design", self.record, arrays)
