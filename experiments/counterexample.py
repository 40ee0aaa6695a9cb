"""The global-CoP counterexample of Nori et al. 2015 (Section 2.3.3, Appendix B), computed and simulated.

The system of Figure A1 (:mod:`experiments.counterexample_model`): two feet on flat ground joined by
two links, symmetric joint torques ``(tau_1, tau_2, tau_3) = (tau, 0, -tau)``. The paper
shows that the global CoP (GCoP, Section 2.3.1) stays at the centre for every ``tau``, while
each foot's FRI (Section 2.2.3) moves linearly with ``tau`` and leaves its support polygon at
``tau = m g l / 6`` (with ``h = l/2``, foot width ``2h``, ``m`` the total mass), after which
the feet tip inward (B.3). This module shows the same three ways, each from the MuJoCo model
and none from the paper's closed forms:

1. **Statics (B.2).** :class:`Statics` solves the closed-chain equilibrium with both feet flat:
   at rest (``qacc = 0``) the contact-free inverse dynamics of MuJoCo (``mj_inverse``, i.e. RNE)
   gives the generalized force that the two contact wrenches must supply,
   ``J_l^T w_l + J_r^T w_r = qfrc_inverse - qfrc_actuator`` (``nv = 6`` equations, 6 unknowns:
   the 12 Newton-Euler equations of B.2 with the internal forces eliminated). The solved
   wrenches are then applied to the contact-free model as external forces; MuJoCo's forward
   dynamics must give ``qacc = 0``, and ``mj_rnePostConstraint`` gives the wrench each foot
   receives from the rest of the system through its ankle. The **FRI** of each foot is
   computed from the foot's own Newton-Euler equation (Goswami 1999; Section 2.2.3: the
   zero-tipping-moment point of ``w_0``, here the ankle wrench plus the foot's weight), and
   compared with the CoP of the solved contact wrench (A7); the **GCoP** is the CoP of the sum
   of the two contact wrenches (Section 2.3.1). The bound is found by bisection on
   ``tau`` of ``max_i |FRI_i| - w/2``.
2. **Pivoting dynamics (B.3).** :func:`pivot_dynamics` assumes instead that each foot pivots
   about its inner edge (the linkage of Figure A1, right: two bilateral point contacts, no
   contact torque) and solves the constrained dynamics ``M qacc + h = S^T tau + J_p^T lambda``,
   ``J_p qacc = 0`` at rest with MuJoCo's mass matrix and bias forces. The feet's angular
   accelerations must be ``qacc_r = -qacc_l = k (6 tau - m g l)`` and the vertical pivot
   forces positive; their sign change is a second, independent bound.
3. **Simulation (MJX).** :func:`make_sweep` steps the MJX model (``mjx.put_model``,
   ``jax.jit(jax.vmap(...))`` of a ``lax.scan`` of ``mjx.step``) for a batch of torques: the
   system settles with ``tau = 0``, then ``tau`` ramps up and is held. A foot "tips" when it
   rotates by more than ``tip_threshold_rad`` within the horizon; ``tau_bound_simulated`` is
   the smallest swept ``tau`` that tips (a coarse sweep, then a fine one inside the bracket,
   same batch size, so one compilation). The GCoP of the simulated contact forces is read from
   the six-axis force plate under the system (``plate_force``/``plate_torque`` sensors).

Precision: float64 (``jax_enable_x64``). The tipping test itself would be fine in float32
(a 5 mrad threshold against rotations of 0.2 mrad below and tens of mrad above the bound),
but the GCoP offset is a quantity that symmetry makes exactly zero, and in float64 the
measured offset is round-off and integration asymmetry (the kinematic tree is rooted at the
left foot), not float32 noise; the test suite runs in float64 anyway (``tests/conftest.py``).

    python -m experiments.counterexample --out DIR [--n-taus 41] [--no-plot]

writes ``DIR/metrics.json`` and ``DIR/counterexample.png`` (skipped, with a message, when
matplotlib is not installed) and prints the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time
from pathlib import Path

import mujoco
import numpy as np

from experiments.counterexample_model import CounterexampleParams, counterexample_model
from wbc_jax._jsonfile import write_report
from wbc_jax.errors import ModelError, ShapeError

SYMMETRIC = np.array([1.0, 0.0, -1.0])  # (tau_1, tau_2, tau_3) = tau * SYMMETRIC (Appendix B.2)


# --------------------------------------------------------------------------- planar helpers
# Planar quantities live in the x-z plane (the paper's x-y plane): a planar wrench at a point P
# is (f_x, f_z, mu) with mu the moment about P, counter-clockwise (about -y) positive; a planar
# Jacobian has the rows (v_x, v_z, omega_ccw).


def _planar_jacobian(m: mujoco.MjModel, d: mujoco.MjData, body: int, point: np.ndarray) -> np.ndarray:
    """(3, nv) planar Jacobian of ``point`` (world coordinates) attached to ``body``."""
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jacp, jacr, np.asarray(point, float), body)
    return np.stack([jacp[0], jacp[2], -jacr[1]])


def _moment_about(w_at_a: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Moment (ccw) about point ``b`` of the planar wrench ``w_at_a`` given at point ``a``
    (points as world 3-vectors): ``mu_b = mu_a + (a - b) x f`` (cf. A6)."""
    r = np.asarray(a, float) - np.asarray(b, float)
    return float(w_at_a[2] + r[0] * w_at_a[1] - r[2] * w_at_a[0])


def _cop_x(w_at_p: np.ndarray, p: np.ndarray) -> float:
    """x of the zero-moment point on the ground ``z = 0`` of the planar wrench ``w_at_p``
    (A7, planar form of the footnote to B.2: ``FRI^x = mu / f^y`` at a point of the ground)."""
    return float(p[0] + _moment_about(w_at_p, p, np.array([p[0], 0.0, 0.0])) / w_at_p[1])


def _cfrc_to_planar(cfrc: np.ndarray, c: np.ndarray, p: np.ndarray) -> np.ndarray:
    """MuJoCo c-frame spatial force ``[torque at c; force]`` (world axes) -> planar wrench at ``p``."""
    torque, force = cfrc[:3], cfrc[3:]
    w_c = np.array([force[0], force[2], -torque[1]])
    return np.array([w_c[0], w_c[1], _moment_about(w_c, c, p)])


# --------------------------------------------------------------------------- statics (B.2)


@dataclasses.dataclass(frozen=True)
class StaticSolution:
    """Equilibrium with both feet flat for joint torques ``taus`` (Appendix B.2).

    Wrenches are planar ``(f_x, f_z, mu_ccw)`` exerted by the ground on the foot at its sole
    centre (the paper's ``f_l, tau_l`` and ``f_r, tau_r``). FRI and CoP values are x offsets
    from the foot's sole centre (the paper's frames ``Sigma_l``, ``Sigma_r``); ``gcop`` is the x
    of the global CoP, the middle of the two feet being ``x = 0``.
    """

    taus: np.ndarray  # (3,) joint torques (tau_1, tau_2, tau_3)
    w_l: np.ndarray  # (3,)
    w_r: np.ndarray  # (3,)
    cop_l: float  # CoP of the solved contact wrench (A7)
    cop_r: float
    fri_l: float  # FRI from the foot's Newton-Euler equation given the ankle wrench (Section 2.2.3)
    fri_r: float
    gcop: float  # global CoP (Section 2.3.1)
    qacc_residual: float  # max |qacc| of the model with the solved wrenches applied (0 at equilibrium)
    base_residual: float  # max |wrench| transmitted through the (unactuated) planar base joints


class Statics:
    """Closed-chain statics of the Figure A1 model in its flat-feet posture (``qpos = 0``).

    All dynamics come from MuJoCo (``mj_inverse``, ``mj_jac``, ``mj_forward``,
    ``mj_rnePostConstraint``) on a copy of the model with contacts disabled; the ground
    contacts are the two unknown wrenches.
    """

    def __init__(self, params: CounterexampleParams = CounterexampleParams()):
        self.params = params
        m = counterexample_model(params)
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        self.m, self.d = m, mujoco.MjData(m)
        body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        site = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
        self.foot_l, self.foot_r, self.link_l = body("left_foot"), body("right_foot"), body("left_link")
        self.sole_l, self.sole_r = site("sole_l"), site("sole_r")
        self.half_width = 0.5 * params.foot_width
        d = self.d
        mujoco.mj_forward(m, d)
        self.p_l, self.p_r = d.site_xpos[self.sole_l].copy(), d.site_xpos[self.sole_r].copy()
        self.J_l = _planar_jacobian(m, d, self.foot_l, self.p_l)
        self.J_r = _planar_jacobian(m, d, self.foot_r, self.p_r)
        A = np.concatenate([self.J_l, self.J_r]).T  # (nv, 6)
        if np.linalg.matrix_rank(A) < 6:
            raise ModelError("counterexample statics: the contact Jacobians are rank deficient")
        self._A = A

    def solve(self, taus) -> StaticSolution:
        """Contact wrenches, FRIs and GCoP at equilibrium for joint torques ``taus`` (3,)."""
        taus = np.asarray(taus, float)
        if taus.shape != (3,):
            raise ShapeError(f"joint torques must have shape (3,), got {taus.shape}")
        m, d = self.m, self.d
        mujoco.mj_resetData(m, d)
        d.ctrl[:] = taus
        mujoco.mj_forward(m, d)  # kinematics, qfrc_actuator
        qfrc_actuator = d.qfrc_actuator.copy()
        d.qacc[:] = 0.0
        mujoco.mj_inverse(m, d)  # qfrc_inverse = M 0 + bias (= gravity at rest), no contacts
        w = np.linalg.solve(self._A, d.qfrc_inverse - qfrc_actuator)
        w_l, w_r = w[:3], w[3:]

        # Check: the solved wrenches, applied as external forces, hold the model still.
        for b, wb, p in ((self.foot_l, w_l, self.p_l), (self.foot_r, w_r, self.p_r)):
            c = d.xipos[b]
            d.xfrc_applied[b, :3] = [wb[0], 0.0, wb[1]]
            d.xfrc_applied[b, 3:] = [0.0, -_moment_about(wb, p, c), 0.0]
        mujoco.mj_forward(m, d)
        qacc_residual = float(np.max(np.abs(d.qacc)))
        mujoco.mj_rnePostConstraint(m, d)  # cfrc_int: wrench from the parent, at subtree_com[root]
        c0 = d.subtree_com[m.body_rootid[self.foot_r]].copy()

        def fri(foot, ankle_from_rest, p):
            # Newton-Euler of the foot at rest: w_ground + w_ankle + weight = 0 (Section 2.2.3):
            # the FRI is the zero-tipping-moment point of the wrench the ground must supply.
            weight = np.array([0.0, -m.body_mass[foot] * self.params.gravity, 0.0])
            weight[2] = _moment_about(weight, d.xipos[foot], p)
            return _cop_x(-(ankle_from_rest + weight), p) - p[0]

        ankle_r = _cfrc_to_planar(d.cfrc_int[self.foot_r], c0, self.p_r)  # right link -> right foot
        ankle_l = -_cfrc_to_planar(d.cfrc_int[self.link_l], c0, self.p_l)  # left link -> left foot
        base = _cfrc_to_planar(d.cfrc_int[self.foot_l], c0, self.p_l)  # world -> left foot (base joints)

        origin = np.zeros(3)
        total = np.array([w_l[0] + w_r[0], w_l[1] + w_r[1],
                          _moment_about(w_l, self.p_l, origin) + _moment_about(w_r, self.p_r, origin)])
        return StaticSolution(
            taus=taus, w_l=w_l, w_r=w_r,
            cop_l=_cop_x(w_l, self.p_l) - self.p_l[0], cop_r=_cop_x(w_r, self.p_r) - self.p_r[0],
            fri_l=fri(self.foot_l, ankle_l, self.p_l), fri_r=fri(self.foot_r, ankle_r, self.p_r),
            gcop=_cop_x(total, origin), qacc_residual=qacc_residual, base_residual=float(np.max(np.abs(base))),
        )

    def fri_margin(self, tau: float) -> float:
        """``max(|FRI_l|, |FRI_r|) - w/2`` for ``taus = tau (1, 0, -1)``: negative while both
        FRIs are inside their feet (Section 2.2.3), zero on the boundary."""
        s = self.solve(tau * SYMMETRIC)
        return max(abs(s.fri_l), abs(s.fri_r)) - self.half_width

    def bound(self, rtol: float = 1e-13) -> float:
        """Smallest ``tau > 0`` at which an FRI reaches the edge of its foot (bisection)."""
        return _first_crossing(self.fri_margin, rtol)


def _first_crossing(f, rtol: float, start: float = 1e-3, max_iter: int = 400) -> float:
    """Bisection for the root of ``f`` on ``tau > 0``, ``f(0) < 0``, bracket grown by doubling."""
    lo, hi = 0.0, start
    if not f(lo) < 0.0:
        raise ValueError("bisection: f(0) must be negative (stable at tau = 0)")
    while f(hi) < 0.0:
        lo, hi = hi, 2.0 * hi
        if hi > 1e12:
            raise ValueError("bisection: no sign change found")
    for _ in range(max_iter):
        if hi - lo <= rtol * hi:
            break
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 0.0 else (lo, mid)
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------- pivoting (B.3)


@dataclasses.dataclass(frozen=True)
class PivotSolution:
    """Both feet pivoting about their inner edges, at rest (Appendix B.3, Figure A1 right)."""

    tau: float
    qacc_l: float  # left foot angular acceleration (ccw positive)
    qacc_r: float  # right foot angular acceleration
    f_l: np.ndarray  # (2,) pivot force (f_x, f_z) on the left foot
    f_r: np.ndarray  # (2,)


def pivot_dynamics(statics: Statics, tau: float) -> PivotSolution:
    """Constrained dynamics with each foot on a bilateral point contact at its inner edge.

    ``[M, -J_p^T; J_p, 0] [qacc; lambda] = [qfrc_actuator - qfrc_bias; 0]`` at ``qvel = 0``
    (so ``Jdot_p qvel = 0``), with M and the bias from MuJoCo. B.3: the edges carry no contact
    torque; the feet's accelerations are ``k (6 tau - m g l)`` with opposite signs.
    """
    m, d = statics.m, statics.d
    mujoco.mj_resetData(m, d)
    d.ctrl[:] = tau * SYMMETRIC
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    hw = statics.half_width
    e_l, e_r = statics.p_l + [hw, 0.0, 0.0], statics.p_r - [hw, 0.0, 0.0]  # inner edges
    Jp = np.concatenate([_planar_jacobian(m, d, statics.foot_l, e_l)[:2],
                         _planar_jacobian(m, d, statics.foot_r, e_r)[:2]])  # (4, nv)
    K = np.block([[M, -Jp.T], [Jp, np.zeros((4, 4))]])
    sol = np.linalg.solve(K, np.concatenate([d.qfrc_actuator - d.qfrc_bias, np.zeros(4)]))
    qacc, lam = sol[:m.nv], sol[m.nv:]
    return PivotSolution(tau=float(tau), qacc_l=float(statics.J_l[2] @ qacc), qacc_r=float(statics.J_r[2] @ qacc),
                         f_l=lam[:2], f_r=lam[2:])


def pivot_bound(statics: Statics, rtol: float = 1e-13) -> float:
    """The ``tau`` at which the pivoting right foot's acceleration changes sign (B.3)."""
    return _first_crossing(lambda t: pivot_dynamics(statics, t).qacc_r, rtol)


# --------------------------------------------------------------------------- simulation (MJX)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Torque profile of a simulated trial and the tipping test.

    ``tau(t) = 0`` for ``t < settle_s`` (the feet sink into the soft contact and settle), then a
    linear ramp to ``tau`` over ``ramp_s`` (slow against the contact's few-ms time constant, so
    quasi-static), then ``tau`` held for ``hold_s``. A foot tips when its pitch changes by more
    than ``tip_threshold_rad``; contact compliance alone rotates the feet by ~0.2 mrad below the
    bound with the default contact settings.
    """

    settle_s: float = 0.03
    ramp_s: float = 0.05
    hold_s: float = 0.12
    tip_threshold_rad: float = 5e-3
    min_normal_force_frac: float = 0.5  # GCoP read only while the plate carries > this x m g

    def __post_init__(self):
        for name in ("settle_s", "ramp_s", "hold_s", "tip_threshold_rad", "min_normal_force_frac"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"SimConfig.{name} must be positive, got {getattr(self, name)!r}")


@functools.lru_cache(maxsize=8)
def make_sweep(params: CounterexampleParams = CounterexampleParams(), config: SimConfig = SimConfig()):
    """A jitted ``taus (B,) -> dict`` that simulates one trial per ``tau`` (``ctrl = tau (1, 0, -1)``).

    Returned arrays: ``t (T,)``; ``pitch (B, T, 2)``, left and right foot pitch (ccw, rad)
    relative to the start; ``gcop (B, T)``, x of the GCoP from the force plate (NaN while the
    plate carries less than ``min_normal_force_frac m g`` or before the torque starts); ``fz
    (B, T)``, the plate's normal force. Compiled once per batch size (cached per parameters).
    """
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    m = counterexample_model(params)
    mx = mjx.put_model(m)
    d_init = mjx.make_data(mx)  # qpos = 0: both feet flat, touching the ground
    dt = float(m.opt.timestep)
    n_steps = int(round((config.settle_s + config.ramp_s + config.hold_s) / dt))
    feet = jnp.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("left_foot", "right_foot")])
    sensor = lambda n: int(m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n)])  # noqa: E731
    i_fz, i_ty = sensor("plate_force") + 2, sensor("plate_torque") + 1
    min_fz = config.min_normal_force_frac * params.total_mass * params.gravity
    direction = jnp.asarray(SYMMETRIC)
    t = (jnp.arange(n_steps) + 1) * dt

    def pitch(d):
        R = d.xmat[feet]  # (2, 3, 3); body x axis in world = R[:, :, 0]
        return jnp.arctan2(R[:, 2, 0], R[:, 0, 0])

    def trial(tau):
        d0 = mjx.forward(mx, d_init)  # traced: eager MJX would compile op by op
        pitch0 = pitch(d0)

        def step(d, k):
            s = jnp.clip((k * dt - config.settle_s) / config.ramp_s, 0.0, 1.0)
            d = mjx.step(mx, d.replace(ctrl=tau * s * direction))
            fz, ty = d.sensordata[i_fz], d.sensordata[i_ty]
            ok = (fz > min_fz) & (k * dt >= config.settle_s)
            gcop = jnp.where(ok, -ty / jnp.where(ok, fz, 1.0), jnp.nan)  # x = mu_ccw / f_z at x = 0
            return d, (pitch(d) - pitch0, gcop, fz)

        _, (p, g, fz) = jax.lax.scan(step, d0, jnp.arange(n_steps))
        return p, g, fz

    run = jax.jit(jax.vmap(trial))

    def sweep(taus):
        taus = jnp.asarray(taus, d_init.qpos.dtype)
        if taus.ndim != 1:
            raise ShapeError(f"taus must be a 1-D batch, got shape {taus.shape}")
        p, g, fz = run(taus)
        return {"t": np.asarray(t), "pitch": np.asarray(p), "gcop": np.asarray(g), "fz": np.asarray(fz)}

    sweep.n_steps, sweep.dt, sweep.dtype, sweep.jitted = n_steps, dt, str(d_init.qpos.dtype), run
    return sweep


def tipped(result: dict, config: SimConfig = SimConfig()) -> np.ndarray:
    """(B,) bool: a foot rotated by more than the threshold within the horizon."""
    return np.max(np.abs(result["pitch"]), axis=(1, 2)) > config.tip_threshold_rad


def simulated_bound(params: CounterexampleParams, config: SimConfig, tau_scale: float, n_taus: int = 41,
                    span=(0.5, 1.5)):
    """Smallest swept ``tau`` at which a foot tips: a coarse sweep over ``span x tau_scale``,
    then a fine sweep of the same size between the last flat and the first tipping ``tau``.

    Returns ``(tau_bound, resolution, coarse, fine)`` with ``coarse``/``fine`` = ``(taus,
    result)``. Raises ``ValueError`` when the coarse sweep has no flat-to-tipping transition.
    """
    sweep = make_sweep(params, config)
    taus = np.linspace(span[0], span[1], n_taus) * tau_scale
    res = sweep(taus)
    tip = tipped(res, config)
    if tip[0] or not tip[-1]:
        raise ValueError(f"no flat-to-tipping transition in tau = {taus[0]:.4g}..{taus[-1]:.4g}")
    if not np.all(tip[np.argmax(tip):]):
        raise ValueError("tipping is not monotone in tau over the coarse sweep")
    i = int(np.argmax(tip))
    fine_taus = np.linspace(taus[i - 1], taus[i], n_taus)
    fine = sweep(fine_taus)
    fine_tip = tipped(fine, config)
    j = int(np.argmax(fine_tip)) if fine_tip.any() else n_taus - 1
    return float(fine_taus[j]), float(fine_taus[1] - fine_taus[0]), (taus, res), (fine_taus, fine)


# --------------------------------------------------------------------------- experiment


def run_experiment(params: CounterexampleParams = CounterexampleParams(), config: SimConfig = SimConfig(),
                   n_taus: int = 41) -> tuple[dict, dict]:
    """All numbers of the experiment; returns ``(metrics, series)`` (series for the plot)."""
    statics = Statics(params)
    formula = params.tau_bound_formula
    t0 = time.perf_counter()
    tau_static = statics.bound()
    tau_pivot = pivot_bound(statics)
    static_s = time.perf_counter() - t0

    taus_static = np.linspace(-2.0, 2.0, 81) * formula
    sols = [statics.solve(tau * SYMMETRIC) for tau in taus_static]
    fri = np.array([[s.fri_l, s.fri_r] for s in sols])
    cop = np.array([[s.cop_l, s.cop_r] for s in sols])
    gcop_static = np.array([s.gcop for s in sols])
    piv = [pivot_dynamics(statics, t) for t in np.linspace(1.0, 1.5, 11) * formula]
    k_fit = np.polyfit([p.tau for p in piv], [p.qacc_r for p in piv], 1)[0] / 6.0

    t0 = time.perf_counter()
    tau_sim, resolution, (c_taus, c_res), (_, f_res) = simulated_bound(params, config, tau_static, n_taus)
    sim_s = time.perf_counter() - t0
    gcop_sim = max(np.nanmax(np.abs(c_res["gcop"])), np.nanmax(np.abs(f_res["gcop"])))  # both sweeps, all t
    rot = np.max(np.abs(c_res["pitch"]), axis=1)  # (B, 2)
    above = c_taus > tau_sim
    inward = bool(np.all(c_res["pitch"][above, -1, 0] < 0) and np.all(c_res["pitch"][above, -1, 1] > 0))

    metrics = {
        "tau_bound_formula": formula,
        "tau_bound_static": tau_static,
        "tau_bound_static_rel_err": abs(tau_static - formula) / formula,
        "tau_bound_pivot": tau_pivot,
        "tau_bound_simulated": tau_sim,
        "tau_bound_simulated_resolution": resolution,
        "tau_bound_simulated_over_formula": tau_sim / formula,
        "gcop_max_offset_m": float(gcop_sim),
        "gcop_max_offset_static_m": float(np.max(np.abs(gcop_static))),
        "gcop_static_tau_range": [float(taus_static[0]), float(taus_static[-1])],
        "gcop_simulated_tau_range": [float(c_taus[0]), float(c_taus[-1])],
        "support_hull_half_width_m": params.l + 0.5 * params.foot_width,
        "gcop_inside_support_hull": bool(gcop_sim < params.l + 0.5 * params.foot_width),
        "foot_half_width_m": 0.5 * params.foot_width,
        "fri_slope_m_per_Nm": float(np.polyfit(taus_static, fri[:, 1], 1)[0]),
        "fri_vs_contact_cop_max_diff_m": float(np.max(np.abs(fri - cop))),
        "static_qacc_residual_max": float(max(s.qacc_residual for s in sols)),
        "pivot_k": float(k_fit),
        "pivot_min_vertical_force_N": float(min(min(p.f_l[1], p.f_r[1]) for p in piv)),
        "sim_feet_tip_inward_above_bound": inward,
        "sim_max_rotation_below_bound_rad": float(rot[c_taus < tau_sim].max()),
        "sim_tip_threshold_rad": config.tip_threshold_rad,
        "sim_horizon_s": config.settle_s + config.ramp_s + config.hold_s,
        "sim_config": dataclasses.asdict(config),
        "sim_n_taus": n_taus,
        "sim_dtype": make_sweep(params, config).dtype,
        "params": dataclasses.asdict(params),
        "total_mass_kg": params.total_mass,
        "static_compute_s": static_s,
        "sim_compile_and_run_s": sim_s,
    }
    series = {"taus_static": taus_static, "fri": fri, "gcop_static": gcop_static, "c_taus": c_taus, "c_res": c_res,
              "formula": formula, "tau_sim": tau_sim, "half_width": 0.5 * params.foot_width,
              "threshold": config.tip_threshold_rad, "hull": params.l + 0.5 * params.foot_width}
    return metrics, series


def plot(series: dict, path: Path) -> bool:
    """Write the figure; returns False (and draws nothing) when matplotlib is missing."""
    try:
        from matplotlib.figure import Figure  # no pyplot: the caller's backend is left alone
    except ImportError:
        return False
    f = series["formula"]
    fig = Figure(figsize=(15, 4.2))
    ax = fig.subplots(1, 3)
    x = series["taus_static"] / f
    ax[0].plot(x, series["fri"][:, 0], label="FRI left foot")
    ax[0].plot(x, series["fri"][:, 1], label="FRI right foot")
    ax[0].plot(x, series["gcop_static"], "k--", label="GCoP (x, middle = 0)")
    for s in (-1, 1):
        ax[0].axhline(s * series["half_width"], color="gray", lw=0.8)
        ax[0].axvline(s, color="r", lw=0.8, ls=":")
    ax[0].set(xlabel="tau / (m g l / 6)", ylabel="offset from sole centre [m]", title="statics (B.2)")
    ax[0].legend(fontsize=8)

    ct, res = series["c_taus"] / f, series["c_res"]
    rot = np.max(np.abs(res["pitch"]), axis=(1, 2))
    ax[1].semilogy(ct, rot, "o-", ms=3, label="max |foot pitch| (MJX)")
    ax[1].axhline(series["threshold"], color="gray", lw=0.8, label="tipping threshold")
    ax[1].axvline(1.0, color="r", lw=0.8, ls=":", label="m g l / 6")
    ax[1].axvline(series["tau_sim"] / f, color="g", lw=0.8, ls="--", label="simulated bound")
    gc = np.nanmax(np.abs(res["gcop"]), axis=1)
    ax1b = ax[1].twinx()
    ax1b.plot(ct, gc, "k.", ms=3)
    ax1b.set_ylabel(f"max |GCoP x| [m] (black dots; support hull +-{series['hull']:.3f} m)")
    ax[1].set(xlabel="tau / (m g l / 6)", title="simulation: foot rotation vs tau")
    ax[1].legend(fontsize=8, loc="upper left")

    for i in np.linspace(0, len(ct) - 1, 6).astype(int):
        ax[2].plot(res["t"], res["pitch"][i, :, 1], label=f"tau = {ct[i]:.2f} x bound")
    ax[2].set(xlabel="t [s]", ylabel="right foot pitch [rad] (ccw)", title="simulation: right foot")
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return True


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder (metrics.json, counterexample.png)")
    ap.add_argument("--n-taus", type=int, default=41, help="batch size of each MJX sweep")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    args.out.mkdir(parents=True, exist_ok=True)
    metrics, series = run_experiment(n_taus=args.n_taus)
    png = args.out / "counterexample.png"
    if args.no_plot:
        metrics["plot"] = None
        print("plot skipped (--no-plot)")
    elif plot(series, png):
        metrics["plot"] = png.name
        print(f"wrote {png}")
    else:
        metrics["plot"] = None
        print("matplotlib is not installed: skipped the plot (pip install matplotlib to get it)")
    write_report(args.out / "metrics.json", metrics)
    f = metrics["tau_bound_formula"]
    print(f"tau bound, formula m g l / 6     : {f:.10f} N m")
    print(f"tau bound, statics (bisection)   : {metrics['tau_bound_static']:.10f} N m "
          f"(rel. err {metrics['tau_bound_static_rel_err']:.1e})")
    print(f"tau bound, pivoting feet (B.3)   : {metrics['tau_bound_pivot']:.10f} N m")
    print(f"tau bound, MJX simulation        : {metrics['tau_bound_simulated']:.6f} N m "
          f"({metrics['tau_bound_simulated_over_formula']:.4f} x formula, resolution "
          f"{metrics['tau_bound_simulated_resolution']:.1e})")
    print(f"GCoP max offset, simulated       : {metrics['gcop_max_offset_m']:.2e} m "
          f"(statics {metrics['gcop_max_offset_static_m']:.1e} m; support hull half width "
          f"{metrics['support_hull_half_width_m']:.3f} m)")
    print(f"feet tip inward above the bound  : {metrics['sim_feet_tip_inward_above_bound']}")
    print(f"wrote {args.out / 'metrics.json'}")
    return metrics


if __name__ == "__main__":
    main()
