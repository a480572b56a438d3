"""One periodic walking step by direct collocation (Hermite–Simpson) and IPOPT.

Unknowns: the step duration T and, at the N + 1 nodes and N midpoints of a uniform mesh,
q, q̇, q̈ and u; the impact solution z = (q̇_e⁺, Λ) at the end of the step; slacks for the
positive and negative parts of each joint's power.

Constraints:

* dynamics, implicitly and at every node and midpoint: τ(q, q̇, q̈) = M q̈ + bias = B u (no
  matrix inverse in the NLP);
* Hermite–Simpson (separated form) for q and q̇ with q̈ as their derivative;
* impact and relabelling: K(q_N) z = r(q_N, q̇_N), x_0 = E_q q_N + E_z z, i.e.
  x(0) = Δ(x(T)) — with the mirror relabelling this is a left/right symmetric gait;
* average speed: the swing foot lands v·T ahead (world x); swing foot on the ground at the
  end and above c·sin(π t/T) at interior nodes; the new swing foot lifts off after impact,
  upwards at ``liftoff_speed`` or faster, and the swing foot lands downwards at
  ``touchdown_speed`` or faster (see *Transversal touchdown* below);
* stance-foot reaction force and impact impulse: normal component ≥ 0, inside the friction
  cone ‖f_t‖ ≤ μ f_n;
* joint-angle and torque bounds;
* energy consistency: over every interval the mechanical energy changes by exactly the
  Simpson-integrated actuator power. Hermite–Simpson alone let IPOPT create ~4.7 J per step
  on RABBIT at N = 10 through large torques right after impact (the flow's energy rose
  while the counted work was −0.05 J); with this constraint it cannot.

Cost (``cost="cmt"``, default): the cost of mechanical transport
CMT = ∫ Σ_j |u_j q̇_j| dt / (m g d), d the step length, plus two documented regularizers
so gaits are smooth rather than bang-bang:

* ``regularization`` (default 10) × the mean squared torque relative to m g l (l the leg
  length). With weight 1 RABBIT's optimum had torque spikes the mesh could not resolve;
* ``smoothing`` (default 0.3) × the mean squared torque rate, made dimensionless by the
  step duration T and m g l: T² mean(u̇²)/(m g l)², differences between neighbouring mesh
  points. Without it the humanoid's CMT optimum switched torques off at most mesh points
  and spiked them at single points; between the points the motion (and the exact orbit's
  torque) oscillated, and the exact CMT was 0.062 against the optimizer's 0.046. With 0.3
  the two agree to 1.3% at N = 16.

The absolute values are split into slack pairs p = p⁺ − p⁻, p± ≥ 0, and the integrals use
the same Simpson weights as the dynamics. ``cost="torque"`` minimizes the mean squared
torque alone.

Transversal touchdown (``touchdown_speed``, ``liftoff_speed``; ``None`` = the robot's entry
in :data:`ROBOT_DEFAULTS`, else 0 = no margin). Without them the CMT optimum of
``five_link_3d`` lands its swing foot tangentially — vertical foot speed 0 at impact, which
saves impact loss — and lifts the other one off at speed 0. The exact orbit's guard
crossing is then a grazing one and its impact time ill-conditioned, and Newton shooting on
the closed loop stalls; a downward touchdown speed and a lift-off speed (its entry in
:data:`ROBOT_DEFAULTS`) keep the crossing transversal. RABBIT and the humanoid keep 0: their
optima land well away from grazing as they are.

Mesh refinement (:func:`design_refined`): solve, then re-solve on a 1.5× finer mesh
warm-started from the last solution, until the CMT estimate changes by less than 1%.

The optimizer's numbers are estimates: every figure reported for a gait is recomputed on
the exact periodic orbit of the closed loop (see :mod:`hybridstab.gait.orbit`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, NotRequired, TypedDict, get_args

import casadi as ca
import numpy as np
from scipy.interpolate import CubicHermiteSpline

from ..models.robot import Robot

GRAVITY_INDEX = 2  # world z

#: Per-robot values for the :class:`GaitSpec` fields left at ``None`` (others: 0).
ROBOT_DEFAULTS: dict[str, dict[str, float]] = {
    "five_link_3d": {"touchdown_speed": 0.2, "liftoff_speed": 0.02},
}

#: Bounds of the step period T (s): at most MAX_PERIOD, and at least MIN_STEP_FRACTION × the
#: step-length guess / speed, i.e. a step at least that fraction of the guess long.
MAX_PERIOD = 3.0
MIN_STEP_FRACTION = 0.2

#: The step NLP's costs (see :class:`GaitSpec`).
Cost = Literal["cmt", "torque"]
COSTS: tuple[Cost, ...] = get_args(Cost)


class Guess(TypedDict):
    """An initial guess of the step NLP: period, and per mesh point (rows) q, q̇, q̈, u; with
    ``z`` = (q̇_e⁺, Λ) of the impact when warm-starting from a solved step."""

    T: float
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    u: np.ndarray
    z: NotRequired[np.ndarray]


class InfeasibleSpecError(ValueError, RuntimeError):
    """A :class:`GaitSpec` that no step can meet, refused before solving: bad input (a
    ``ValueError``) and a failed design (a ``RuntimeError``, which the design's callers
    catch)."""


def period_bounds(spec: GaitSpec, step_length_guess: float, what: str = "") -> tuple[float, float]:
    """(T_min, T_max) of the step NLP for ``spec`` and a step-length guess (m); raises
    :class:`InfeasibleSpecError`, naming ``speed`` and its feasible range, when T_min > T_max
    (``what`` names the robot in the message)."""
    shortest = MIN_STEP_FRACTION * step_length_guess
    low = shortest / spec.speed
    if low > MAX_PERIOD:
        raise InfeasibleSpecError(
            f"gait spec: speed = {spec.speed:g} m/s is infeasible{what}: a step lasts at most "
            f"{MAX_PERIOD:g} s and is at least {MIN_STEP_FRACTION:g} × step_length_guess "
            f"({step_length_guess:.4g} m) = {shortest:.4g} m long, so speed must be ≥ "
            f"{shortest / MAX_PERIOD:.4g} m/s "
            f"(or step_length_guess ≤ {spec.speed * MAX_PERIOD / MIN_STEP_FRACTION:.4g} m)"
        )
    return low, MAX_PERIOD


@dataclass(frozen=True)
class GaitSpec:
    """What gait to design; defaults for a human-sized robot at a slow walk."""

    speed: float = 0.6
    intervals: int = 16
    step_length_guess: float | None = None  # default: 0.45 × leg length
    mu: float = 0.6
    clearance: float = 0.03
    torque_limit: float = 200.0
    cost: Cost = "cmt"
    regularization: float = 10.0
    smoothing: float = 0.3
    touchdown_speed: float | None = None  # m/s, downward swing foot at impact; None: robot's
    liftoff_speed: float | None = None  # m/s, upward new swing foot after impact; None: robot's
    max_iter: int = 1000
    tol: float = 1e-8

    def __post_init__(self) -> None:
        def number(
            value: float | None, low: float, strict: bool = False, optional: bool = False
        ) -> bool:
            if value is None:
                return optional
            # inf passes the comparisons (and nan fails them): a step at inf m/s is no gait.
            try:
                finite = math.isfinite(value)
            except TypeError:
                return False
            return finite and (value > low if strict else value >= low)

        checks = {
            "speed": number(self.speed, 0, strict=True),
            "intervals": self.intervals >= 4,
            "step_length_guess": number(self.step_length_guess, 0, strict=True, optional=True),
            "mu": number(self.mu, 0, strict=True),
            "clearance": number(self.clearance, 0),
            "torque_limit": number(self.torque_limit, 0, strict=True),
            "cost": self.cost in COSTS,
            "regularization": number(self.regularization, 0),
            "smoothing": number(self.smoothing, 0),
            "touchdown_speed": number(self.touchdown_speed, 0, optional=True),
            "liftoff_speed": number(self.liftoff_speed, 0, optional=True),
            "tol": number(self.tol, 0, strict=True),
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"gait spec: invalid {name} = {getattr(self, name)!r}")
        if self.step_length_guess is not None:  # else the robot's guess decides, at design
            period_bounds(self, self.step_length_guess)


def resolve_spec(robot: Robot, spec: GaitSpec) -> GaitSpec:
    """``spec`` with its ``None`` margins replaced by the robot's defaults (or 0)."""
    defaults = ROBOT_DEFAULTS.get(robot.desc.name, {})
    touchdown, liftoff = spec.touchdown_speed, spec.liftoff_speed
    return dataclasses.replace(
        spec,
        touchdown_speed=defaults.get("touchdown_speed", 0.0) if touchdown is None else touchdown,
        liftoff_speed=defaults.get("liftoff_speed", 0.0) if liftoff is None else liftoff,
    )


@dataclass
class CollocationResult:
    """The optimizer's step: mesh times, states, accelerations, torques and statistics."""

    spec: GaitSpec
    t: np.ndarray  # (2N + 1,) node and midpoint times
    q: np.ndarray  # (2N + 1, nq)
    dq: np.ndarray
    ddq: np.ndarray
    u: np.ndarray  # (2N + 1, m)
    T: float
    z: np.ndarray  # impact solution (q̇_e⁺, Λ)
    estimates: dict[str, float]
    stats: dict = field(default_factory=dict)

    @property
    def x_minus(self) -> np.ndarray:
        return np.concatenate((self.q[-1], self.dq[-1]))


def _leg_length(robot: Robot) -> float:
    """Hip-to-foot distance with straight legs (q = 0): the stance foot's depth below the base."""
    qe = robot.functions["qe"](np.zeros(robot.nq))
    return float(np.array(qe).ravel()[robot._world_axes().index(GRAVITY_INDEX)])


def step_length_guess(robot: Robot, spec: GaitSpec) -> float:
    return spec.step_length_guess or 0.45 * _leg_length(robot)


def initial_guess(robot: Robot, spec: GaitSpec, seed: int = 0) -> Guess:
    """A symmetric straight-legged stride: stance leg from −α to α, swing leg back to front.

    ``seed`` > 0 scales the step length by 1 + 0.1 ξ, ξ ~ N(0, 1) from that seed.
    """
    names = robot.coordinates
    L = _leg_length(robot)
    d = step_length_guess(robot, spec)
    if seed:
        d *= 1.0 + 0.1 * np.random.default_rng(seed).standard_normal()
    alpha = float(np.arcsin(min(0.9, d / (2 * L))))
    T = d / spec.speed
    n_pts = 2 * spec.intervals + 1
    tau = np.linspace(0.0, 1.0, n_pts)
    # Typed np.ndarray, not 2-D: numpy's stubs give a 2-D np.gradient a pair even with axis=0.
    q: np.ndarray = np.zeros((n_pts, robot.nq))
    # Positive pitch swings a foot backwards: the stance foot starts ahead (−α).
    q[:, names.index("stance_hip_pitch")] = -alpha + 2 * alpha * tau
    q[:, names.index("swing_hip_pitch")] = alpha - 2 * alpha * tau
    q[:, names.index("stance_knee")] = 0.1
    q[:, names.index("swing_knee")] = 0.1 + 0.6 * np.sin(np.pi * tau)
    if not robot.planar:
        # Feet under the hip midpoint (legs tilted inwards), so gravity's lateral moment
        # about the stance foot starts small; the relabelling maps this guess to itself.
        hip_y = abs(float(robot.desc.joint_origin("stance_hip_roll")[1]))
        tilt = float(np.arcsin(min(0.5, hip_y / L)))
        q[:, names.index("stance_hip_roll")] = tilt
        q[:, names.index("swing_hip_roll")] = -tilt
    dq = np.gradient(q, tau * T, axis=0)
    ddq = np.gradient(dq, tau * T, axis=0)
    return {"T": T, "q": q, "dq": dq, "ddq": ddq, "u": np.zeros((n_pts, robot.m))}


def joint_bounds(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """Angle bounds (rad). Torso yaw is held within ±0.15: with ±0.6 the humanoid's optimum
    swung it to ±0.35 rad, a twisting rather than a human-like walk."""
    lower, upper = [], []
    for name in robot.coordinates:
        if name.endswith("knee"):
            lo, hi = 0.0, 2.0
        elif name.endswith("hip_pitch"):
            lo, hi = -1.2, 1.2
        elif name.endswith("hip_roll"):
            lo, hi = -0.5, 0.5
        elif name == "torso_yaw":
            lo, hi = -0.15, 0.15
        else:  # torso roll, pitch
            lo, hi = -0.6, 0.6
        joint = next((j for j in robot.desc.joints if j.name == name), None)
        if joint is not None:  # the robot's own limits, where its file has them
            lo = lo if joint.lower is None else max(lo, joint.lower)
            hi = hi if joint.upper is None else min(hi, joint.upper)
            if not lo < hi:
                raise InfeasibleSpecError(
                    f"{robot.desc.name}: {name}: its limits [{joint.lower}, {joint.upper}] leave "
                    "no range for the gait's bounds (knees bend positive, hips ±1.2 rad)"
                )
        lower.append(lo)
        upper.append(hi)
    return np.array(lower), np.array(upper)


def torque_bounds(robot: Robot, spec: GaitSpec) -> np.ndarray:
    """Per actuator: the spec's torque limit, or the joint's effort limit where lower."""
    efforts = {j.name: j.effort for j in robot.desc.joints if j.effort is not None}
    return np.array([min(spec.torque_limit, efforts.get(n, np.inf)) for n in robot.desc.actuated])


def design_step(
    robot: Robot,
    spec: GaitSpec = GaitSpec(),
    *,
    guess: Guess | None = None,
    seed: int = 0,
    verbose: bool = False,
    ipopt: dict | None = None,
) -> CollocationResult:
    """Solve the step NLP for ``robot``; raises ``RuntimeError`` when IPOPT fails.

    ``ipopt`` adds or overrides IPOPT options (e.g. ``{"mu_init": 1e-3}``). The result's
    ``spec`` has the robot's margins filled in (:func:`resolve_spec`). A speed the period
    bounds exclude raises :class:`InfeasibleSpecError` before solving; an IPOPT failure's
    message gives its return status, iterations and its most violated constraints."""
    spec = resolve_spec(robot, spec)
    T_min, T_max = period_bounds(spec, step_length_guess(robot, spec), f" for {robot.desc.name}")
    # One constraint family at a time, always in this order: IPOPT's iterates depend on the
    # order of the constraint rows.
    nlp = _StepNLP(robot, spec)
    nlp.add_dynamics()
    nlp.add_collocation()
    nlp.add_impact()
    nlp.add_swing_foot()
    nlp.add_bounds(T_min, T_max)
    nlp.add_energy_consistency()
    nlp.set_cost()
    nlp.set_initial(guess or initial_guess(robot, spec, seed))
    return nlp.solve(verbose, ipopt)


class _StepNLP:
    """The step NLP of :func:`design_step` (see the module docstring) in a CasADi Opti: its
    unknowns, and one method per constraint family, as FROST adds each by its own method.
    Each constraint is added through :meth:`constrain`, which names its rows for
    :func:`_failure`."""

    def __init__(self, robot: Robot, spec: GaitSpec) -> None:
        """The unknowns for ``spec`` (resolved): T, and q, q̇, q̈, u and the power slacks at
        the 2N + 1 mesh points (columns), the impact solution z; no constraints yet."""
        self.robot, self.spec = robot, spec
        self.fns = robot.trajectory_functions
        N, nq, m = spec.intervals, robot.nq, robot.m
        self.n_pts = n_pts = 2 * N + 1
        self.iz, self.tangential = robot.contact_axes
        self.weight = robot.desc.total_mass * robot.desc.gravity
        self.leg = _leg_length(robot)
        self.actuated = [robot.coordinates.index(a) for a in robot.desc.actuated]
        self.Eq, self.Ez = robot.impact_maps
        self.opti = opti = ca.Opti()
        self.groups: list[tuple[str, int, int]] = []  # (what, first row, end row) of opti.g
        self.T = opti.variable()
        self.Q = opti.variable(nq, n_pts)
        self.DQ = opti.variable(nq, n_pts)
        self.DDQ = opti.variable(nq, n_pts)
        self.U = opti.variable(m, n_pts)
        self.Z = opti.variable(self.Ez.shape[1])
        self.Pp = opti.variable(m, n_pts)
        self.Pm = opti.variable(m, n_pts)
        self.h = self.T / N
        self.power = self.U * self.DQ[self.actuated, :]  # u_j q̇_j per actuator and point

    def constrain(self, what: str, *constraints: ca.MX) -> None:
        """Add ``constraints`` as one group of rows named ``what``."""
        first = self.opti.ng
        for constraint in constraints:
            self.opti.subject_to(constraint)
        self.groups.append((what, first, self.opti.ng))

    def add_dynamics(self) -> None:
        """τ(q, q̇, q̈) = B u at every point, and the stance foot's reaction force: normal
        component ≥ 0, inside the friction cone ‖f_t‖ ≤ μ f_n (one mapped call)."""
        Q, DQ, U, iz = self.Q, self.DQ, self.U, self.iz
        tau, grf = self.fns["inverse_dynamics"].map(self.n_pts)(Q, DQ, self.DDQ)
        B = ca.DM(self.robot.input_matrix(np.zeros(self.robot.nq)))
        self.constrain("dynamics", ca.vec(tau - ca.mtimes(B, U)) == 0)
        fn_z = grf[iz, :]
        self.constrain("stance normal force ≥ 0", fn_z >= 0)
        ft2 = sum(grf[k, :] ** 2 for k in self.tangential)
        self.constrain("stance friction cone (mu)", ca.vec(ft2 - self.spec.mu**2 * fn_z**2) <= 0)

    def add_collocation(self) -> None:
        """Hermite–Simpson in separated form over each interval, for q and q̇ with q̈ as
        their derivative."""
        h = self.h
        for k in range(self.spec.intervals):
            a, mid, b = 2 * k, 2 * k + 1, 2 * k + 2
            for X, dX in ((self.Q, self.DQ), (self.DQ, self.DDQ)):
                self.constrain(
                    "Hermite–Simpson collocation",
                    X[:, b] - X[:, a] - h / 6 * (dX[:, a] + 4 * dX[:, mid] + dX[:, b]) == 0,
                    X[:, mid] - (X[:, a] + X[:, b]) / 2 - h / 8 * (dX[:, a] - dX[:, b]) == 0,
                )

    def add_impact(self) -> None:
        """Impact with relabelling, x(0) = Δ(x(T)): K(q_N) z = r(q_N, q̇_N) and x_0 = E_q q_N
        + E_z z; the impulse's normal component ≥ 0, inside the friction cone."""
        Q, DQ, Z, iz, mu = self.Q, self.DQ, self.Z, self.iz, self.spec.mu
        K, r = self.fns["kkt"](ca.vertcat(Q[:, -1], DQ[:, -1]))
        self.constrain("impact", ca.mtimes(K, Z) - r == 0)
        x0 = ca.mtimes(ca.DM(self.Eq), Q[:, -1]) + ca.mtimes(ca.DM(self.Ez), Z)
        self.constrain("periodicity x(0) = Δ(x(T))", ca.vertcat(Q[:, 0], DQ[:, 0]) - x0 == 0)
        impulse = Z[self.robot.tree.ne :]
        self.constrain("impact normal impulse ≥ 0", impulse[iz] >= 0)
        self.constrain(
            "impact friction cone (mu)",
            sum(impulse[k] ** 2 for k in self.tangential) - mu**2 * impulse[iz] ** 2 <= 0,
        )

    def add_swing_foot(self) -> None:
        """At the nodes: the swing foot lands v·T ahead, on the ground, clears c·sin(π t/T)
        in between; the old stance foot lifts off at ``liftoff_speed`` or faster, and the
        swing foot lands at ``touchdown_speed`` or faster where that is set."""
        spec, N = self.spec, self.spec.intervals
        pos, vel = self.fns["swing_foot"].map(N + 1)(self.Q[:, ::2], self.DQ[:, ::2])
        self.constrain("swing foot on the ground at impact", pos[2, -1] == 0)
        self.constrain("step length = speed × T", pos[0, -1] == spec.speed * self.T)
        clearance = spec.clearance * np.sin(np.pi * np.arange(1, N) / N)
        self.constrain("swing-foot clearance", pos[2, 1:-1] - ca.DM(clearance).T >= 0)
        assert spec.liftoff_speed is not None, "resolve_spec fills the liftoff speed"
        self.constrain("liftoff_speed", vel[2, 0] >= spec.liftoff_speed)
        if spec.touchdown_speed:
            self.constrain("touchdown_speed", vel[2, -1] <= -spec.touchdown_speed)

    def add_bounds(self, T_min: float, T_max: float) -> None:
        """Joint angles (:func:`joint_bounds`), torques (:func:`torque_bounds`) and the
        period within [T_min, T_max]."""
        opti, n_pts = self.opti, self.n_pts
        lo, hi = joint_bounds(self.robot)
        self.constrain(
            "joint-angle bounds",
            opti.bounded(np.tile(lo[:, None], n_pts), self.Q, np.tile(hi[:, None], n_pts)),
        )
        tau_max = np.tile(torque_bounds(self.robot, self.spec)[:, None], n_pts)
        self.constrain("torque_limit", opti.bounded(-tau_max, self.U, tau_max))
        self.constrain("step-period bounds", opti.bounded(T_min, self.T, T_max))

    def add_energy_consistency(self) -> None:
        """Over each interval the mechanical energy changes by exactly the Simpson-integrated
        actuator power, the work the cost counts, so the optimizer cannot feed on
        discretization error."""
        N = self.spec.intervals
        E = self.robot.functions["energy"].map(N + 1)(self.Q[:, ::2], self.DQ[:, ::2])
        p_total = ca.sum1(self.power)
        self.constrain(
            "energy consistency",
            E[1:] - E[:-1] - self.h / 6 * (p_total[0:-1:2] + 4 * p_total[1::2] + p_total[2::2])
            == 0,
        )

    def set_cost(self) -> None:
        """The power slacks p = p⁺ − p⁻, p± ≥ 0 and the cost of ``spec.cost`` (module
        docstring), its integrals with the Simpson weights the dynamics use; keeps
        ``simpson_weights``, ``step_length``, ``torque_sq`` and ``rate_sq`` for the estimates."""
        spec, T, h, U, Pp, Pm = self.spec, self.T, self.h, self.U, self.Pp, self.Pm
        simpson = np.zeros(self.n_pts)
        simpson[0::2] = 2.0
        simpson[1::2] = 4.0
        simpson[0] = simpson[-1] = 1.0
        self.simpson_weights = w = ca.DM(simpson / 6.0)  # ∫ g dt ≈ h Σ w_i g_i
        self.constrain(
            "power slacks", ca.vec(self.power - (Pp - Pm)) == 0, ca.vec(Pp) >= 0, ca.vec(Pm) >= 0
        )
        self.step_length = d = spec.speed * T
        mgl_sq = (self.weight * self.leg) ** 2
        work_abs = h * ca.mtimes(ca.sum1(Pp + Pm), w)
        self.torque_sq = h * ca.mtimes(ca.sum1(U**2), w) / (T * mgl_sq)
        cmt = work_abs / (self.weight * d)
        # Mean squared torque rate, made dimensionless by the step duration and m g l.
        self.rate_sq = ca.sumsqr(ca.diff(U, 1, 1)) * T / (h / 2) / mgl_sq
        if spec.cost == "cmt":
            self.opti.minimize(
                cmt + spec.regularization * self.torque_sq + spec.smoothing * self.rate_sq
            )
        else:
            self.opti.minimize(self.torque_sq)

    def set_initial(self, g: Guess) -> None:
        """Start from the guess ``g``; the slacks from its powers, z where it has one."""
        opti = self.opti
        opti.set_initial(self.T, g["T"])
        opti.set_initial(self.Q, g["q"].T)
        opti.set_initial(self.DQ, g["dq"].T)
        opti.set_initial(self.DDQ, g["ddq"].T)
        opti.set_initial(self.U, g["u"].T)
        p0 = g["u"] * g["dq"][:, self.actuated]
        opti.set_initial(self.Pp, np.maximum(p0, 0).T)
        opti.set_initial(self.Pm, np.maximum(-p0, 0).T)
        if "z" in g:
            opti.set_initial(self.Z, g["z"])

    def solve(self, verbose: bool, ipopt: dict | None) -> CollocationResult:
        """Solve by IPOPT (``ipopt`` adds or overrides its options); raises ``RuntimeError``
        with :func:`_failure`'s line when it fails."""
        opti = self.opti
        opti.solver(
            "ipopt",
            {"print_time": False, "expand": True},
            {
                "max_iter": self.spec.max_iter,
                "tol": self.spec.tol,
                "print_level": 5 if verbose else 0,
                "sb": "yes",
                "mu_strategy": "adaptive",
                **(ipopt or {}),
            },
        )
        start = time.perf_counter()
        try:
            solved = opti.solve()
        except RuntimeError as exc:
            raise RuntimeError(_failure(opti, exc, self.groups)) from None
        elapsed = time.perf_counter() - start
        return self.result(solved, elapsed)

    def result(self, solved: ca.OptiSol, elapsed: float) -> CollocationResult:
        """The solved step, with the optimizer's estimates from the solution itself (the
        slacks are free under cost="torque", so the CMT comes from |u_j q̇_j|)."""
        spec, n_pts, nq, m = self.spec, self.n_pts, self.robot.nq, self.robot.m
        stats = self.opti.stats()
        val = solved.value
        T_opt = float(val(self.T))
        p_abs = np.abs(np.array(val(self.power)).reshape(m, n_pts)).sum(axis=0)
        w_num = np.array(self.simpson_weights).ravel()
        return CollocationResult(
            spec=spec,
            t=np.linspace(0.0, T_opt, n_pts),
            q=np.array(val(self.Q)).T.reshape(n_pts, nq),
            dq=np.array(val(self.DQ)).T.reshape(n_pts, nq),
            ddq=np.array(val(self.DDQ)).T.reshape(n_pts, nq),
            u=np.array(val(self.U)).T.reshape(n_pts, m),
            T=T_opt,
            z=np.array(val(self.Z)).ravel(),
            estimates={
                "cmt": float(
                    T_opt / spec.intervals * (w_num @ p_abs) / (self.weight * spec.speed * T_opt)
                ),
                "torque_sq": float(val(self.torque_sq)),
                "torque_rate_sq": float(val(self.rate_sq)),
                "step_length": float(val(self.step_length)),
            },
            stats={
                "status": stats["return_status"],
                "iterations": int(stats["iter_count"]),
                "seconds": elapsed,
            },
        )


def _failure(opti: ca.Opti, exc: RuntimeError, groups: list[tuple[str, int, int]]) -> str:
    """One line on why ``opti.solve()`` raised ``exc``: IPOPT's return status, iterations and
    the constraint groups most violated at its last iterate; or, when IPOPT never ran,
    CasADi's reason."""
    try:
        stats = opti.stats()
    except RuntimeError:  # refused before IPOPT ran (an ill-posed problem): no stats exist
        reason = str(exc).strip().splitlines()[-1]
        return f"IPOPT did not run: {reason}"
    status = stats.get("return_status", "unknown")
    message = f"IPOPT failed: {status} after {stats.get('iter_count', '?')} iterations"
    try:
        g = np.asarray(opti.debug.value(opti.g), dtype=float).ravel()
        lbg = np.asarray(opti.debug.value(opti.lbg), dtype=float).ravel()
        ubg = np.asarray(opti.debug.value(opti.ubg), dtype=float).ravel()
    except RuntimeError:
        g = None
    if g is not None and g.size == lbg.size == ubg.size:
        violation = np.maximum(np.maximum(lbg - g, g - ubg), 0.0)
        worst: dict[str, float] = {}
        for what, first, end in groups:
            if end > first:
                worst[what] = max(worst.get(what, 0.0), float(violation[first:end].max()))
        top = sorted(((v, w) for w, v in worst.items() if v > 1e-6), reverse=True)[:3]
        if top:
            listed = ", ".join(f"{what} by {v:.2g}" for v, what in top)
            message += f"; most violated at its last iterate: {listed}"
    return message + "; try more --intervals, another --seed, or a smaller speed"


def resample(step: CollocationResult, intervals: int) -> Guess:
    """An initial guess on a uniform mesh of ``intervals`` from a solved step: q and q̇ by
    their cubic Hermite interpolants in time, q̈ and u piecewise linearly."""
    t = np.linspace(0.0, step.T, 2 * intervals + 1)
    q = CubicHermiteSpline(step.t, step.q, step.dq, axis=0)(t)
    dq = CubicHermiteSpline(step.t, step.dq, step.ddq, axis=0)(t)

    def linear(values: np.ndarray) -> np.ndarray:
        return np.column_stack([np.interp(t, step.t, v) for v in values.T])

    return {
        "T": step.T,
        "q": q,
        "dq": dq,
        "ddq": linear(step.ddq),
        "u": linear(step.u),
        "z": step.z,
    }


#: IPOPT options for a solve that starts from a neighbouring mesh's primal solution (no
#: multipliers are carried over): start the barrier small and push the guess off the bounds
#: only slightly: the neighbouring mesh's solution is already near the optimum.
WARM_START = {
    "mu_init": 1e-5,
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
}


@dataclass(frozen=True)
class MeshLevel:
    """One solve of the refinement sequence."""

    intervals: int
    cmt_estimate: float
    iterations: int
    seconds: float

    @classmethod
    def of(cls, step: CollocationResult) -> MeshLevel:
        return cls(
            step.spec.intervals,
            step.estimates["cmt"],
            step.stats["iterations"],
            step.stats["seconds"],
        )


def design_refined(
    robot: Robot,
    spec: GaitSpec = GaitSpec(),
    *,
    seed: int = 0,
    cmt_tol: float = 0.01,
    max_intervals: int = 64,
    progress: Callable[[MeshLevel], object] | None = None,
) -> tuple[CollocationResult, list[MeshLevel]]:
    """Solve on ``spec.intervals``, then on meshes 1.5× finer, each warm-started from the
    last, until the CMT estimate changes by less than ``cmt_tol`` (relative).

    The warm start keeps IPOPT on the same local optimum, so the change measures the
    discretization alone. Raises ``RuntimeError`` if IPOPT fails, or if ``max_intervals``
    is reached before the CMT settles. ``progress(level)`` is called after each solve.
    """
    step = design_step(robot, spec, seed=seed)
    levels = [MeshLevel.of(step)]
    if progress:
        progress(levels[-1])
    while True:
        finer = int(np.ceil(1.5 * levels[-1].intervals))
        if finer > max_intervals:
            raise RuntimeError(
                f"mesh refinement: the CMT estimate still changed by more than {cmt_tol:.1%} "
                f"at {levels[-1].intervals} intervals; raise max_intervals or cmt_tol"
            )
        fine_spec = dataclasses.replace(spec, intervals=finer)
        step = design_step(
            robot, fine_spec, guess=resample(step, finer), seed=seed, ipopt=WARM_START
        )
        level = MeshLevel.of(step)
        levels.append(level)
        if progress:
            progress(level)
        if abs(level.cmt_estimate - levels[-2].cmt_estimate) <= cmt_tol * abs(
            levels[-2].cmt_estimate
        ):
            return step, levels
