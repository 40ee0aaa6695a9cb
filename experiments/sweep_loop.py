"""One closed-loop rollout of a sweep: named parameters in, per-rollout metrics out.

The parameters of :data:`PARAMETERS` (all scalars, all traced, so a batch of rollouts is one
``vmap``) are applied to a *base* experiment (:func:`make_base`: the double-support or the
four-contact experiment, its plant, the controller's model, the actuation layer) by
:func:`apply_parameters`; :func:`rollout_metrics` runs
:func:`wbc_jax.sim.rollout` with a :class:`MetricsReducer`, so the metrics of
:data:`METRICS` are running reductions in the scan carry: nothing per control step is kept
(memory per rollout is that of one plant state, whatever the horizon).

Where each parameter acts:

* controller gains (``com_omega``, ``com_damping_ratio``, ``angular_damping``, ``posture_kp``,
  ``posture_damping_ratio``) and the CoM reference (``com_amplitude``, ``com_frequency``):
  :class:`wbc_jax.control.ControllerParams`;
* the controller's model (``mass_error``, ``com_shift_x/y/z``): the controller's ``Robot``
  gets other inertial parameters (:meth:`wbc_jax.Robot.with_inertial_parameters`, traced), the
  plant keeps the true ones;
* the plant (``friction``, ``table_height``, pushes): the MJX model's ``geom_friction`` and
  ``geom_pos``, and ``xfrc_applied`` on the base over ``[push_time, push_time + push_duration)``;
* the sensors (``ft_noise``, ``ft_noise_torque``, ``ft_bias``, ``ft_bias_torque``) and the
  motors (``motor_coeff_error``): they reach the loop through the F/T-based torque estimator
  and the joint-torque controller, so they need ``actuation = "motor"``.
"""

from __future__ import annotations

import copy
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wbc_jax.sim.sweep import Parameter

from experiments.double_support import JOINT_LIMIT_TOL, joint_ranges
from wbc_jax.control import MomentumGains
from wbc_jax.control.controller import POSTURE_KP
from wbc_jax.control.qp import SOLVED as QP_SOLVED


PARAMETERS = {
    "com_omega": Parameter(8.0, "rad/s", "CoM stiffness K_p^com = m omega^2 (m: the controller model's mass)", 0.0,
                           strict_low=True),
    "com_damping_ratio": Parameter(1.0, "", "linear momentum damping K_d^h = 2 zeta omega", 0.0),
    "angular_damping": Parameter(10.0, "1/s", "angular momentum damping K_d^h (angular rows)", 0.0),
    "posture_kp": Parameter(POSTURE_KP, "1/s^2", "postural task stiffness (every joint); default: the robot "
                                                "description's [controller] posture_kp, else 30", 0.0),
    "posture_damping_ratio": Parameter(1.0, "", "postural damping kd = 2 zeta sqrt(kp)", 0.0),
    "com_amplitude": Parameter(0.02, "m", "CoM sinusoid amplitude A (eq. 18)"),
    "com_frequency": Parameter(0.15, "Hz", "CoM sinusoid frequency f_r (eq. 18)", 0.0),
    "mass_error": Parameter(0.0, "", "controller model: every body's mass and inertia scaled by 1 + e", -1.0,
                            strict_low=True),
    "com_shift_x": Parameter(0.0, "m", "controller model: every body's CoM moved so that the whole-body CoM at "
                                       "the home posture moves by this along world x"),
    "com_shift_y": Parameter(0.0, "m", "as com_shift_x, world y"),
    "com_shift_z": Parameter(0.0, "m", "as com_shift_x, world z"),
    "friction": Parameter(1.0, "", "plant: sliding friction coefficient of every geom (feet, ground, table)", 0.0,
                          strict_low=True),
    "push_impulse": Parameter(0.0, "N s", "plant: impulse of a horizontal push on the base (0: no push)", 0.0),
    "push_direction": Parameter(90.0, "deg", "push direction in the ground plane, from world x towards y"),
    "push_time": Parameter(1.5, "s", "push start", 0.0),
    "push_duration": Parameter(0.05, "s", "push duration (constant force impulse / duration)", 0.0,
                               strict_low=True),
    "table_height": Parameter(0.0, "m", "plant: table moved up by this (four contacts)", needs="arms"),
    "ft_noise": Parameter(0.0, "N", "std of the F/T force noise (every sensor, every reading)", 0.0, needs="motor"),
    "ft_noise_torque": Parameter("ft_noise", "N m", "std of the F/T torque noise (default: ft_noise's value)", 0.0,
                                 needs="motor"),
    "ft_bias": Parameter(0.0, "N", "F/T force bias: this magnitude along a random direction per sensor and rollout",
                         0.0, needs="motor"),
    "ft_bias_torque": Parameter(0.0, "N m", "F/T torque bias, as ft_bias", 0.0, needs="motor"),
    "motor_coeff_error": Parameter(0.0, "", "controller's motor coefficients = the plant's true ones x (1 + e)",
                                   -1.0, strict_low=True, needs="motor"),
}


def parameters_for(robot) -> dict:
    """:data:`PARAMETERS` with the defaults of ``robot`` (a name or model path): the posture
    stiffness of its description's ``[controller]`` table where it has one."""
    from wbc_jax.robot.loading import controller_defaults

    kp = controller_defaults(robot).get("posture_kp")
    if kp is None:
        return PARAMETERS
    return dict(PARAMETERS, posture_kp=PARAMETERS["posture_kp"]._replace(default=kp))

# per-rollout metrics (the columns of a sweep's results besides the parameters); NaN marks a
# metric that does not apply (e.g. the estimator error under ideal actuation)
METRICS = {
    "success": "not fell and both feet's CoP stayed inside their soles (min_cop_margin > 0) and the TSID never failed "
               "and no joint reached a limit of its range (joint_limit_s = 0)",
    "fell": "the base dropped more than 0.1 m below its height after the first control period",
    "fall_time_s": "first time the base was that low (NaN: never)",
    "com_rms_error_m": "norm of the RMS CoM error [x, y, z] over the evaluation window (3 reference periods after "
                       "settling; four contacts: the whole run)",
    "com_rms_error_x_m": "RMS of CoM minus reference along x over the evaluation window",
    "com_rms_error_y_m": "same, y",
    "com_rms_error_z_m": "same, z",
    "min_cop_margin_l_m": "smallest signed distance of the left foot's CoP to its sole border (positive inside)",
    "min_cop_margin_r_m": "same, right foot",
    "min_cop_margin_m": "min of both feet",
    "max_friction_cone_violation_N": "largest |f_t| - mu f_n of either foot's net contact force (0 when inside)",
    "min_normal_force_N": "smallest normal force of either foot",
    "arm_force_rel_error": "(four contacts) worst |f_n - f_d| / f_d of both arms from 1 s after each arm's first "
                           "skin contact (NaN: no arm regulated that long)",
    "torque_saturation_s": "time with a desired joint torque at or beyond its actuator range, or (motor) a voltage "
                           "at the amplifier saturation",
    "torque_tracking_rms_Nm": "RMS of the plant's joint torque minus the desired one over the evaluation window",
    "estimator_error_rms_Nm": "(motor) RMS of the F/T-based joint-torque estimate minus the true joint torque at the "
                              "readings, over the evaluation window (NaN under ideal actuation)",
    "tsid_ok_fraction": "fraction of control steps whose TSID succeeded",
    "qp_solved_fraction": "(QP controller) fraction of control steps whose QP reached the solver's tolerance "
                          "(status solved; NaN under the analytic controller)",
    "posture_rms_error_rad": "RMS of the joint positions minus the posture reference over the joints and the "
                             "evaluation window",
    "max_posture_error_rad": "largest |q - q_des| of any joint over the evaluation window",
    "joint_limit_s": "time with a joint within 1e-3 rad of a limit of its range (the joint limit's contact forces are "
                     "outside the controller's model), whole run",
    "limit_joint": "the joint (index in the robot's joint order; -1: none) that spent the longest time within 1e-3 rad "
                   "of a limit of its range, whole run",
    "limit_joint_upper": "whether that time was at the joint's upper limit (false: lower, or no joint)",
    "limit_joint_time_s": "the time that joint spent at that limit",
    "first_limit_joint": "the first joint to come within 1e-3 rad of a limit (-1: none; the lowest index on a tie)",
    "first_limit_time_s": "when it did (NaN: never)",
    "plant_overflow": "(warp plant) a plant step ran out of contact or constraint slots, so the rollout's physics are "
                      "not valid (never for the jax plant, whose slots are static); such a rollout is no success",
    "plant_diverged": "the plant's state (qpos) became non-finite: the simulation diverged, the metrics after it are "
                      "NaN or meaningless and fell may be missed; such a rollout is no success",
}

EVAL_PERIODS = 3  # the double-support experiment's evaluation window: 3 reference periods of 0.15 Hz
REF_FREQUENCY = 0.15


@dataclasses.dataclass(frozen=True)
class BaseSpec:
    """Static (hashable) description of a sweep's base experiment."""

    experiment: str = "double_support"  # or "four_contacts"
    robot: str = "iCubGazeboV2_5"  # icub-models name or generated MJCF path
    duration: float = 8.0
    actuation: str = "ideal"  # or "motor"
    dtype: str = "float64"
    true_motor_seed: int = 0
    true_motor_spread: float = 0.3
    settle: float = 1.0
    solver_iterations: int = 0  # plant constraint-solver iteration limit (0: the model's own)
    solver_ls_iterations: int = 0  # its line-search iteration limit (0: the model's own)
    plant_contacts: str = "all"  # "feet": the plant collides only the soles with the ground
    knee_bend: float = 0.0  # rad: start and hold the crouched posture of double_support.bent_knee_posture
    plant_impl: str = "jax"  # MJX implementation of the plant (wbc_jax.sim.PLANT_IMPLS)
    stop_at_fall: bool = False  # a rollout stops simulating (plant parked, metrics frozen) once it has fallen
    controller: str = "analytic"  # or "qp" (wbc_jax.control.ControllerKind)


def _cast_tree(tree, dtype):
    def cast(x):
        if isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


def make_base(spec: BaseSpec) -> dict:
    """Host side: the base experiment of ``spec`` (robot, plant, params, cfg, ...), checked."""
    from wbc_jax.actuation import make_motor_actuation, true_motor_coefficients

    dtype = jnp.dtype(spec.dtype)
    if spec.experiment == "double_support":
        from experiments.double_support import setup

        e = setup(spec.robot, duration=spec.duration, dtype=dtype, knee_bend=spec.knee_bend,
                  controller=spec.controller)
        e["arm_points"] = None
    elif spec.experiment == "four_contacts":
        from experiments.four_contacts import setup

        if spec.knee_bend or spec.controller != "analytic":
            from wbc_jax.errors import DesignError

            raise DesignError("knee_bend and the QP controller are for double_support")
        e = setup(spec.robot, duration=spec.duration, dtype=dtype)
        e["robot"] = e["robot"].astype(dtype)
    else:
        from wbc_jax.errors import DesignError

        raise DesignError(f"unknown experiment {spec.experiment!r}; known: double_support, four_contacts")
    e["cfg"] = dataclasses.replace(e["cfg"], settle=spec.settle)
    if spec.plant_contacts == "feet":
        from wbc_jax.sim import feet_only_contacts

        e["plant"] = feet_only_contacts(e["plant"])
    elif spec.plant_contacts != "all":
        from wbc_jax.errors import DesignError

        raise DesignError(f"plant_contacts {spec.plant_contacts!r}: 'all' or 'feet'")
    plant = e["plant"]
    from wbc_jax.sim import PLANT_IMPLS

    if spec.plant_impl not in PLANT_IMPLS:
        from wbc_jax.errors import DesignError

        raise DesignError(f"plant_impl {spec.plant_impl!r}: 'jax' or 'warp'")
    if spec.plant_impl == "warp" and dtype != jnp.float32:
        from wbc_jax.errors import DesignError

        raise DesignError(f"plant_impl 'warp' runs in float32 (MuJoCo Warp has no float64), not {dtype}")
    if spec.plant_impl != "jax":
        from wbc_jax.sim import make_plant

        # MuJoCo Warp takes its solver limits from the MuJoCo model it is built from
        m = copy.deepcopy(plant.mj_model)
        m.opt.iterations = int(spec.solver_iterations or m.opt.iterations)
        m.opt.ls_iterations = int(spec.solver_ls_iterations or m.opt.ls_iterations)
        plant = make_plant(m, spec.plant_impl)
    pm = _cast_tree(plant.mjx_model, dtype)
    if spec.plant_impl == "jax" and (spec.solver_iterations or spec.solver_ls_iterations):
        pm = pm.replace(opt=pm.opt.replace(iterations=int(spec.solver_iterations or pm.opt.iterations),
                                           ls_iterations=int(spec.solver_ls_iterations or pm.opt.ls_iterations)))
    plant = dataclasses.replace(plant, mjx_model=pm)
    e["plant"] = plant
    robot, m = e["robot"], plant.mj_model
    e["actuation"] = None
    if spec.actuation == "motor":
        from wbc_jax.actuation import robot_transmission

        tr = robot_transmission(robot, dtype=dtype)
        true = true_motor_coefficients(tr, spec.true_motor_seed, spec.true_motor_spread, dtype)
        e["actuation"] = make_motor_actuation(robot, plant, e["cfg"], None, true, sole_centres=e["centres"],
                                              arm_points=e.get("arm_points"), qpos=e["qpos0"], dtype=dtype)
    # body rotations at the home posture (the CoM shifts are defined there), rows of inertial_params
    d = mujoco.MjData(m)
    d.qpos[:] = e["qpos0"]
    mujoco.mj_kinematics(m, d)
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in robot.body_names]
    e["body_rot"] = jnp.asarray(d.xmat[ids].reshape(-1, 3, 3), dtype)
    e["base_body"] = int(m.jnt_bodyid[0])
    e["table_geom"] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    ctrl_range = np.asarray(m.actuator_ctrlrange, np.float64)
    limited = np.asarray(m.actuator_ctrllimited, bool)
    e["torque_limit"] = jnp.asarray(np.where(limited, np.minimum(-ctrl_range[:, 0], ctrl_range[:, 1]), np.inf), dtype)
    e["polygons_j"] = [jnp.asarray(v, dtype) for v in e["polygons"]]
    e["joint_range"] = jnp.asarray(joint_ranges(m, robot.joint_names), dtype)
    e["spec"] = spec
    e["dtype"] = dtype
    return e


def perturbed_inertials(pi0, body_rot, mass_error, com_shift):
    """Inertial parameters (nb, 10) of a controller model: masses, first moments and inertias
    scaled by ``1 + mass_error`` (CoMs unchanged), then every body's CoM moved by
    ``R_b^T com_shift`` (``body_rot`` (nb, 3, 3) the body rotations at the home posture), the
    inertia about the body origin moved with it (parallel axes, so the rotational inertia about
    the CoM is unchanged and the parameters stay physically consistent)."""
    pi = pi0 * (1.0 + mass_error)
    m, h = pi[:, 0], pi[:, 1:4]
    safe_m = jnp.where(m > 0, m, 1.0)
    c = h / safe_m[:, None]
    dlt = jnp.einsum("bji,j->bi", body_rot, com_shift)
    c_new = c + dlt

    def steiner(cc):  # m (|c|^2 I - c c^T): [xx, xy, xz, yy, yz, zz]
        sq = jnp.sum(cc * cc, -1)
        full = sq[:, None, None] * jnp.eye(3, dtype=cc.dtype) - cc[:, :, None] * cc[:, None, :]
        return m[:, None] * jnp.stack([full[:, 0, 0], full[:, 0, 1], full[:, 0, 2], full[:, 1, 1], full[:, 1, 2],
                                       full[:, 2, 2]], -1)

    I_new = pi[:, 4:] - steiner(c) + steiner(c_new)
    moved = jnp.concatenate([m[:, None], m[:, None] * c_new, I_new], -1)
    return jnp.where((m > 0)[:, None], moved, pi)


def apply_parameters(base: dict, p: dict, key):
    """Traced: the rollout inputs of one parameter row ``p`` (name -> scalar, every name of
    :data:`PARAMETERS`): ``dict(robot, plant, params, actuation, disturbance, ft_bias, key)``."""
    from wbc_jax.dynamics import total_mass

    dt = base["dtype"]
    f = {k: jnp.asarray(v, dt) for k, v in p.items()}
    robot0 = base["robot"]
    shift = jnp.stack([f["com_shift_x"], f["com_shift_y"], f["com_shift_z"]])
    robot = robot0.with_inertial_parameters(
        perturbed_inertials(robot0.inertial_params, base["body_rot"], f["mass_error"], shift))
    mass = total_mass(robot)
    n = robot.n_joints
    w = f["com_omega"]
    kd = jnp.stack([2 * f["com_damping_ratio"] * w] * 3 + [f["angular_damping"]] * 3)
    gains = MomentumGains(kp_com=jnp.full(3, mass * w ** 2, dt), kd_momentum=kd.astype(dt))
    ft_noise = jnp.stack([f["ft_noise"]] * 3 + [f["ft_noise_torque"]] * 3)
    params = dataclasses.replace(base["params"], posture_kp=jnp.full(n, f["posture_kp"], dt),
                                 posture_kd=jnp.full(n, 2 * f["posture_damping_ratio"] * jnp.sqrt(f["posture_kp"]), dt),
                                 momentum=gains, com_amplitude=f["com_amplitude"], com_frequency=f["com_frequency"],
                                 ft_noise=ft_noise.astype(dt))
    plant = base["plant"]
    m = plant.mjx_model
    m = m.replace(geom_friction=m.geom_friction.at[:, 0].set(f["friction"]))
    if base["table_geom"] >= 0:
        m = m.replace(geom_pos=m.geom_pos.at[base["table_geom"], 2].add(f["table_height"]))
    plant = dataclasses.replace(plant, mjx_model=m)
    k_roll, k_bias = jax.random.split(key)
    nft = len(robot.ft_sensors)
    unit = lambda k: (lambda v: v / jnp.linalg.norm(v, axis=-1, keepdims=True))(  # noqa: E731
        jax.random.normal(k, (nft, 3), dt))
    kb1, kb2 = jax.random.split(k_bias)
    ft_bias = jnp.concatenate([f["ft_bias"] * unit(kb1), f["ft_bias_torque"] * unit(kb2)], -1)
    base_body = base["base_body"]
    a = jnp.deg2rad(f["push_direction"])
    force = f["push_impulse"] / f["push_duration"] * jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros((), dt)])

    def disturbance(pm, d):
        on = (d.time >= f["push_time"]) & (d.time < f["push_time"] + f["push_duration"])
        xf = jnp.zeros_like(d.xfrc_applied)
        return xf.at[base_body, :3].set(jnp.where(on, force, 0.0).astype(xf.dtype))

    actuation = base["actuation"]
    if actuation is not None:
        coeffs = jax.tree_util.tree_map(lambda c: c * (1.0 + f["motor_coeff_error"]), actuation.true_coeffs)
        actuation = actuation.replace(coeffs=coeffs)
    return dict(robot=robot, plant=plant, params=params, actuation=actuation, disturbance=disturbance,
                ft_bias=ft_bias, key=k_roll, mu=f["friction"])


def foot_cop_margins(log, polygons):
    """Per step: CoP margins (2,) (positive inside), normal forces (2,), cone terms |f_t| (2,)
    of both feet from the plant's contact wrenches (:func:`experiments.double_support.foot_cops`
    and ``polygon_margin`` in JAX)."""
    W = log["foot_wrench_world"]
    P = log["sole_pos"]
    R = log["sole_rot"].reshape(P.shape[:-1] + (3, 3))
    fw = W[..., :3]
    tau_o = W[..., 3:] - jnp.cross(P, fw)
    f_s = jnp.einsum("...ji,...j->...i", R, fw)
    t_s = jnp.einsum("...ji,...j->...i", R, tau_o)
    fn = f_s[..., 2]
    safe = jnp.where(jnp.abs(fn) > 1e-9, fn, 1.0)
    cop = jnp.stack([-t_s[..., 1] / safe, t_s[..., 0] / safe], -1)
    margins = []
    for k, v in enumerate(polygons):
        e = jnp.roll(v, -1, 0) - v
        nrm = jnp.stack([e[:, 1], -e[:, 0]], -1) / jnp.linalg.norm(e, axis=1, keepdims=True)
        margins.append(-jnp.max(nrm @ cop[k] - jnp.sum(nrm * v, -1)))
    return jnp.stack(margins), fn, jnp.linalg.norm(f_s[..., :2], axis=-1)


@dataclasses.dataclass(frozen=True)
class MetricsReducer:
    """Running reductions of the per-step logs of :func:`wbc_jax.sim.rollout` into
    the metrics of :data:`METRICS` (see ``rollout``'s ``reducer``)."""

    polygons: tuple  # two (k, 2) sole polygons
    cfg: object  # LoopConfig
    mu: jax.Array
    torque_limit: jax.Array  # (n,)
    v_max: object  # () or None (ideal actuation)
    arm_force: jax.Array
    dtype: object
    joint_range: jax.Array = None  # (n, 2) of :func:`experiments.double_support.joint_ranges`; None: no joint-limit metric (0)
    stops: bool = False  # the design's stop_at_fall: ``halted`` once fallen (see ``rollout``'s ``reducer``)

    @property
    def n_joints(self) -> int:
        """The joints whose limit times are kept (1 placeholder without ``joint_range``)."""
        return 1 if self.joint_range is None else int(self.joint_range.shape[0])

    def halted(self, a):
        """Traced: whether the rollout has fallen by the last reduced control period."""
        return ~jnp.isnan(a["fall_time"])

    def init(self):
        z = jnp.zeros((), self.dtype)
        inf = jnp.asarray(jnp.inf, self.dtype)
        return dict(k=jnp.zeros((), jnp.int32), h0=z, fall_time=jnp.asarray(jnp.nan, self.dtype),
                    com_sq=jnp.zeros(3, self.dtype), n_win=z, margin=jnp.full(2, inf), cone=-inf, fn_min=inf,
                    sat=z, trk_sq=z, est_sq=z, tsid=z, qp_solved=z, qp_steps=z, arm_first=jnp.full(2, inf), arm_err=-inf, post_sq=z,
                    post_max=z, at_limit=z, overflow=jnp.zeros((), bool), diverged=jnp.zeros((), bool),
                    limit_t=jnp.zeros((2, self.n_joints), self.dtype), first_joint=jnp.asarray(-1, jnp.int32),
                    first_time=jnp.asarray(jnp.nan, self.dtype))

    def update(self, a, log):
        cfg = self.cfg
        t = log["t"]
        h = log["base_height"]
        h0 = jnp.where(a["k"] == 0, h, a["h0"])
        low = h < h0 - 0.1
        fall_time = jnp.where(jnp.isnan(a["fall_time"]) & low, t + cfg.control_dt, a["fall_time"])
        # the experiments' evaluation windows: 3 reference periods after settling (double support),
        # the whole run (four contacts, as experiments.four_contacts)
        win = jnp.ones((), bool) if cfg.arms else (t >= cfg.settle) & (t <= cfg.settle + EVAL_PERIODS / REF_FREQUENCY)
        wf = win.astype(self.dtype)
        err = log["com"] - log["com_des"]
        margin, fn, ft = foot_cop_margins(log, self.polygons)
        n = log["tau"].shape[-1]
        sat = jnp.any(jnp.abs(log["tau"]) >= self.torque_limit)
        if "voltage" in log and self.v_max is not None:
            sat = sat | jnp.any(jnp.abs(log["voltage"]) >= self.v_max * (1 - 1e-6))
        trk = jnp.sum((log["tau_applied"] - log["tau"]) ** 2) / n
        est = jnp.sum((log["tau_hat"] - log["tau_applied_at_sample"]) ** 2) / n if "tau_hat" in log else 0.0
        dq = log["q"] - log["q_des"]
        at_limit = jnp.zeros((), bool)
        at_joint = jnp.zeros((2, self.n_joints), bool)  # (lower, upper) x joints
        if self.joint_range is not None:
            lo, hi = self.joint_range[:, 0], self.joint_range[:, 1]
            at_joint = jnp.stack([log["q"] <= lo + JOINT_LIMIT_TOL, log["q"] >= hi - JOINT_LIMIT_TOL])
            at_limit = jnp.any(at_joint)
        hit = jnp.any(at_joint, 0)
        new_first = (a["first_joint"] < 0) & at_limit
        out = dict(a, k=a["k"] + 1, h0=h0, fall_time=fall_time, com_sq=a["com_sq"] + wf * err ** 2,
                   n_win=a["n_win"] + wf, margin=jnp.minimum(a["margin"], margin),
                   cone=jnp.maximum(a["cone"], jnp.max(ft - self.mu * fn)), fn_min=jnp.minimum(a["fn_min"], fn.min()),
                   sat=a["sat"] + sat.astype(self.dtype) * cfg.control_dt, trk_sq=a["trk_sq"] + wf * trk,
                   est_sq=a["est_sq"] + wf * est, tsid=a["tsid"] + log["tsid_ok"].astype(self.dtype),
                   qp_solved=a["qp_solved"] + (jnp.asarray(log["qp_status"] == QP_SOLVED, self.dtype)
                                               if log.get("qp_status") is not None else 0.0),
                   qp_steps=a["qp_steps"] + (1.0 if log.get("qp_status") is not None else 0.0),
                   post_sq=a["post_sq"] + wf * jnp.mean(dq ** 2),
                   post_max=jnp.maximum(a["post_max"], jnp.where(win, jnp.max(jnp.abs(dq)), 0.0)),
                   at_limit=a["at_limit"] + at_limit.astype(self.dtype) * cfg.control_dt,
                   limit_t=a["limit_t"] + at_joint.astype(self.dtype) * cfg.control_dt,
                   first_joint=jnp.where(new_first, jnp.argmax(hit).astype(jnp.int32), a["first_joint"]),
                   first_time=jnp.where(new_first, t, a["first_time"]),
                   overflow=a["overflow"] | jnp.asarray(log.get("plant_overflow", False)),
                   diverged=a["diverged"] | ~jnp.all(jnp.isfinite(log["qpos"] if "qpos" in log else h)))
        if cfg.arms:
            skin = log["skin"]
            first = jnp.where(skin & jnp.isinf(a["arm_first"]), t, a["arm_first"])
            fz = log["arm_wrench_world"][:, 2]
            rel = jnp.abs(fz - self.arm_force) / self.arm_force
            counted = t >= first + 1.0
            out.update(arm_first=first, arm_err=jnp.maximum(a["arm_err"], jnp.max(jnp.where(counted, rel, -jnp.inf))))
        return out

    def finalize(self, a):
        nan = jnp.asarray(jnp.nan, self.dtype)
        n_win = jnp.maximum(a["n_win"], 1.0)
        com = jnp.sqrt(a["com_sq"] / n_win)
        fell = ~jnp.isnan(a["fall_time"])
        margin = jnp.min(a["margin"])
        # counts, not the quotient: a GPU divides by multiplying with a rounded reciprocal, and
        # 150 / 150 came out as 0.99999994 there, which made every rollout a failure
        k = jnp.maximum(a["k"], 1).astype(self.dtype)
        tsid_all = a["tsid"] >= k
        tsid_frac = jnp.where(tsid_all, jnp.asarray(1.0, self.dtype), a["tsid"] / k)
        worst = jnp.argmax(a["limit_t"].reshape(-1))  # (lower, upper) x joints, flattened
        any_limit = jnp.max(a["limit_t"]) > 0
        return dict(success=(~fell) & (margin > 0) & tsid_all & (a["at_limit"] == 0) & ~a["overflow"] & ~a["diverged"],
                    fell=fell,
                    fall_time_s=a["fall_time"],
                    com_rms_error_m=jnp.linalg.norm(com), com_rms_error_x_m=com[0], com_rms_error_y_m=com[1],
                    com_rms_error_z_m=com[2], min_cop_margin_l_m=a["margin"][0], min_cop_margin_r_m=a["margin"][1],
                    min_cop_margin_m=margin, max_friction_cone_violation_N=jnp.maximum(a["cone"], 0.0),
                    min_normal_force_N=a["fn_min"],
                    arm_force_rel_error=jnp.where(jnp.isfinite(a["arm_err"]), a["arm_err"], nan),
                    torque_saturation_s=a["sat"], torque_tracking_rms_Nm=jnp.sqrt(a["trk_sq"] / n_win),
                    estimator_error_rms_Nm=(jnp.sqrt(a["est_sq"] / n_win) if self.v_max is not None else nan),
                    tsid_ok_fraction=tsid_frac,
                    qp_solved_fraction=jnp.where(a["qp_steps"] > 0,
                                                 jnp.where(a["qp_solved"] >= a["qp_steps"], 1.0,
                                                           a["qp_solved"] / jnp.maximum(a["qp_steps"], 1.0)),
                                                 nan).astype(self.dtype),
                    posture_rms_error_rad=jnp.sqrt(a["post_sq"] / n_win),
                    max_posture_error_rad=a["post_max"], joint_limit_s=a["at_limit"],
                    limit_joint=jnp.where(any_limit, worst % self.n_joints, -1).astype(jnp.int32),
                    limit_joint_upper=any_limit & (worst >= self.n_joints),
                    limit_joint_time_s=jnp.max(a["limit_t"]), first_limit_joint=a["first_joint"],
                    first_limit_time_s=a["first_time"], plant_overflow=a["overflow"], plant_diverged=a["diverged"])


def rollout_inputs(base: dict, p: dict, key):
    """(positional and keyword arguments of ``rollout``, the reducer) for one parameter row."""
    x = apply_parameters(base, p, key)
    act = x["actuation"]
    reducer = MetricsReducer(tuple(base["polygons_j"]), base["cfg"], x["mu"], base["torque_limit"],
                             None if act is None else act.v_max, x["params"].arm_force, base["dtype"],
                             base.get("joint_range"), stops=base["spec"].stop_at_fall)
    from wbc_jax.actuation import ideal_actuation

    kwargs = dict(actuation=act if act is not None else ideal_actuation, sole_centres=base["centres"],
                  arm_points=base.get("arm_points"), disturbance=x["disturbance"], ft_bias=x["ft_bias"])
    args = (x["robot"], x["plant"], x["params"], base["cfg"], base["qpos0"], x["key"])
    return args, kwargs, reducer


def rollout_kwargs(base: dict, p: dict, key) -> dict:
    """Traced: the keyword arguments of ``rollout`` (the reducer included) for one parameter row
    (what :func:`wbc_jax.sim.recycle.recycled_rollouts` takes)."""
    args, kwargs, reducer = rollout_inputs(base, p, key)
    names = ("robot", "plant", "params", "cfg", "qpos0", "key")
    return dict(zip(names, args), **kwargs, reducer=reducer)


def rollout_metrics(base: dict, p: dict, key):
    """Traced: the metrics (dict of scalars, :data:`METRICS`) of one rollout."""
    from wbc_jax.sim import rollout

    args, kwargs, reducer = rollout_inputs(base, p, key)
    return rollout(*args, **kwargs, reducer=reducer)


def rollout_logs(base: dict, p: dict, key):
    """Traced: the full per-step logs of the same rollout (tests, plots)."""
    from wbc_jax.sim import rollout

    args, kwargs, _ = rollout_inputs(base, p, key)
    return rollout(*args, **kwargs)
