"""Excitation trajectories and simulated identification datasets (MJX, in batch).

Excitation
----------
A finite Fourier series per joint (Swevers et al. 1997), base frequency ``f`` (Hz),
``omega = 2 pi f``, ``L`` harmonics::

    q_i(t)   = q0_i + sum_l  a_il / (omega l) sin(omega l t) - b_il / (omega l) cos(omega l t)
    qd_i(t)  = sum_l  a_il cos(omega l t) + b_il sin(omega l t)
    qdd_i(t) = sum_l  omega l (b_il cos(omega l t) - a_il sin(omega l t))

periodic with period ``1 / f``. Since ``|q_i - q0_i| <= sum_l |(a_il, b_il)| / (omega l)``
(and likewise for the velocity and acceleration), :func:`random_fourier_excitation` draws
random coefficients (harmonic ``l`` with a ``1 / l`` weight) and scales each joint so that
these *bounds* stay within ``[lower + margin, upper - margin]`` of the joint limits, under
``max_velocity`` and ``max_acceleration``: every sample of the trajectory is within the
limits, whatever its length.

Plant and data
--------------
:func:`pole_plant` builds the simulated robot the way the iCub is identified, **fixed on a
pole** by its root link: the official model regenerated with a fixed base (no ground; contacts
and constraint forces off, so the joint limits are not enforced by the simulator: the
excitation stays inside them), its inertial parameters replaced by the plant's ``parameters``
(e.g. CAD perturbed by :func:`perturb_parameters`), its joint damping cancelled by the motors
(removed from the model), and its F/T sensors kept (the touch sensors, which need contacts,
removed). :func:`simulate_excitation` tracks a batch of excitations in one
``jit(vmap(lax.scan))`` of MJX steps (the model's 1 ms time step, semi-implicit Euler): joint torque =
inverse dynamics of the *CAD* model at the reference (a feed-forward that does not know the
plant) + PD on the tracking error (gains scaled by the CAD mass-matrix diagonal). Each
recorded sample is the pre-step
state with the acceleration and the F/T readings MuJoCo computed for it (``mjx.forward`` +
``mjx.sensor_acc``), so positions, velocities, accelerations and wrenches are mutually exact.

The dataset (:class:`identification.inertial.InertialDataset`) holds the base pose of the pole,
zero base velocity and acceleration, the F/T readings in URDF convention
(:func:`wbc_jax.estimation.ft_from_mujoco`), and ``generalized_forces`` = the rigid-body
inverse dynamics of the floating-base robot with the plant's parameters (base wrench = the
wrench the pole exerts; joint torques without joint damping: what ideal joint-torque sensors
and a six-axis pole sensor would read; the tests compare it with MuJoCo's ``mj_inverse``).
:func:`add_noise` adds the sensor noise of :class:`NoiseModel`.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from identification.base_parameters import IdentificationError, joint_limits
from identification.noise import NoiseModel

__all__ = ["FourierExcitation", "random_fourier_excitation", "perturb_parameters", "PolePlant", "pole_plant",
           "within_torque_limits", "simulate_excitation", "NoiseModel", "add_noise"]


@dataclasses.dataclass(frozen=True)
class FourierExcitation:
    """Finite Fourier series of every joint (see the module doc).

    Attributes:
      joint_names: (n,) joint order of the arrays.
      q0: (n,) rad, the offsets. a, b: (n, L) rad/s, the coefficients. frequency: Hz, ``f``.
    """

    joint_names: tuple
    q0: np.ndarray
    a: np.ndarray
    b: np.ndarray
    frequency: float

    @property
    def n_harmonics(self) -> int:
        return int(self.a.shape[1])

    def evaluate(self, t):
        """``(q, qd, qdd)`` each (T, n) at times ``t`` (T,) s (NumPy or JAX)."""
        xp = jnp if isinstance(t, jax.Array) else np
        w = 2 * np.pi * self.frequency
        lw = w * np.arange(1, self.n_harmonics + 1)  # (L,)
        ph = xp.asarray(t)[:, None] * lw[None, :]  # (T, L)
        s, c = xp.sin(ph), xp.cos(ph)
        a, b = xp.asarray(self.a), xp.asarray(self.b)
        q = xp.asarray(self.q0) + (s / lw) @ a.T - (c / lw) @ b.T
        qd = c @ a.T + s @ b.T
        qdd = (c * lw) @ b.T - (s * lw) @ a.T
        return q, qd, qdd

    def bounds(self):
        """(n,) bounds of ``|q - q0|``, ``|qd|``, ``|qdd|`` over all times."""
        amp = np.hypot(self.a, self.b)
        lw = 2 * np.pi * self.frequency * np.arange(1, self.n_harmonics + 1)
        return (amp / lw).sum(1), amp.sum(1), (amp * lw).sum(1)


def random_fourier_excitation(robot, seed=0, n_harmonics=5, frequency=0.2, margin=0.05, max_velocity=2.0,
                              max_acceleration=20.0, joints=None, posture=None) -> FourierExcitation:
    """A random excitation within the joint limits (see the module doc).

    Args:
      robot: the robot (its joint limits and joint order).
      n_harmonics, frequency: ``L`` and ``f`` (Hz): the highest frequency is ``L f``.
      margin: rad kept from each joint limit.
      max_velocity, max_acceleration: rad/s and rad/s^2 bounds per joint.
      joints: names of the joints that move (default: all); the others stay at ``posture``.
      posture: (n,) rad, where the still joints stay (default: the middle of their range,
        clipped to zero where zero is inside).
    """
    rng = np.random.default_rng(seed)
    lo, hi = joint_limits(robot)
    n = robot.n_joints
    moving = np.ones(n, bool) if joints is None else np.isin(robot.joint_names, list(joints))
    if joints is not None:
        unknown = sorted(set(joints) - set(robot.joint_names))
        if unknown:
            raise IdentificationError(f"unknown joints {unknown} for the excitation")
    half = 0.5 * (hi - lo) - margin
    if np.any(half[moving] <= 0):
        bad = [robot.joint_names[i] for i in np.flatnonzero(moving & (half <= 0))]
        raise IdentificationError(f"joints {bad} have a range smaller than twice the margin {margin} rad")
    center = 0.5 * (lo + hi)
    if posture is None:
        posture = np.clip(0.0, lo + margin, hi - margin)
    posture = np.broadcast_to(np.asarray(posture, np.float64), (n,))
    L = n_harmonics
    weight = 1.0 / np.arange(1, L + 1)
    a = rng.normal(size=(n, L)) * weight
    b = rng.normal(size=(n, L)) * weight
    ex = FourierExcitation(tuple(robot.joint_names), center, a, b, float(frequency))
    bq, bv, ba = ex.bounds()
    scale = np.minimum.reduce([half / bq, max_velocity / bv, max_acceleration / ba])
    scale = np.where(moving, scale, 0.0)
    q0 = np.where(moving, center, posture)
    return FourierExcitation(tuple(robot.joint_names), q0, a * scale[:, None], b * scale[:, None], float(frequency))


def perturb_parameters(pi, seed=0, mass=0.2, com=(0.01, 0.02), inertia=0.3) -> np.ndarray:
    """(n_bodies, 10) physically valid parameters perturbed from ``pi`` (e.g. CAD), per body:
    mass times a factor uniform in ``[1 - mass, 1 + mass]``; CoM moved by a distance uniform in
    ``com`` (m) in a random direction; the principal second moments about the CoM
    (``Sigma_c = tr(I_c)/2 - I_c``, whose non-negativity is physical consistency) each times a
    factor uniform in ``[1 - inertia, 1 + inertia]`` (so every principal moment of inertia
    changes by at most ``inertia``, and the triangle inequalities keep holding), principal axes
    kept. Host-side."""
    rng = np.random.default_rng(seed)
    out = []
    for p in np.asarray(pi, np.float64).reshape(-1, 10):
        m, h = p[0], p[1:4]
        Io = _sym(p[4:])
        c = h / m
        Ic = Io - m * (c @ c * np.eye(3) - np.outer(c, c))
        w, V = np.linalg.eigh(0.5 * np.trace(Ic) * np.eye(3) - Ic)  # Sigma_c, PSD
        w = np.maximum(w, 0.0) * rng.uniform(1 - inertia, 1 + inertia, size=3)
        Sig = V @ np.diag(w) @ V.T
        m2 = m * rng.uniform(1 - mass, 1 + mass)
        u = rng.normal(size=3)
        c2 = c + rng.uniform(*com) * u / np.linalg.norm(u)
        Ic2 = np.trace(Sig) * np.eye(3) - Sig
        Io2 = Ic2 + m2 * (c2 @ c2 * np.eye(3) - np.outer(c2, c2))
        out.append([m2, *(m2 * c2), Io2[0, 0], Io2[0, 1], Io2[0, 2], Io2[1, 1], Io2[1, 2], Io2[2, 2]])
    return np.asarray(out)


def _sym(v):
    xx, xy, xz, yy, yz, zz = v
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


# --- the plant ---------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class PolePlant:
    """A fixed-base (pole) MuJoCo/MJX plant of a robot (see the module doc).

    Attributes:
      name: the robot name. mj_model, mjx_model: the plant (plant parameters).
      robot: the floating-base :class:`wbc_jax.Robot` with the plant's parameters (ground truth).
      fixed_robot: a fixed-base ``Robot`` of the plant model (its F/T sensor addresses).
      cad_fixed: the same with the CAD parameters (the tracking controller's model).
      base_pose: (position (3,), quaternion wxyz (4,)) of the root link on the pole.
      parameters: (n_bodies, 10) the plant's parameters, ``robot.body_names`` order.
    """

    name: str
    mj_model: object
    mjx_model: object
    robot: object
    fixed_robot: object
    cad_fixed: object
    base_pose: tuple
    parameters: np.ndarray


def pole_plant(robot_name="iCubGazeboV2_5", parameters=None, base_pose=None) -> PolePlant:
    """The pole-mounted plant of an ``icub-models`` robot with inertial ``parameters``
    (n_bodies, 10) in the floating robot's ``body_names`` order (default: CAD), the root link
    at ``base_pose = (position, quaternion wxyz)`` (default: the model's standing pose)."""
    import wbc_jax
    from wbc_jax.robot import mujoco_inertials_from_parameters, robot_from_mujoco
    from wbc_jax.robot.generate import generate

    floating = wbc_jax.load_robot(robot_name)
    if str(robot_name).lower().endswith((".xml", ".mjcf")):
        # a generated (floating-base) MJCF: fix its root by deleting the free joint, so the
        # pole plant runs where icub-models is not installed
        spec = mujoco.MjSpec.from_file(str(robot_name))
        free = [j for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_FREE]
        if not free:
            raise IdentificationError(f"{robot_name}: expected a floating-base MJCF (one free joint)")
        for j in free:
            spec.delete(j)
        for k in list(spec.keys):  # keyframes hold the free joint's 7 coordinates
            spec.delete(k)
    else:
        spec = mujoco.MjSpec.from_string(generate(robot_name, floating_base=False, scene="none"))
    for s in list(spec.sensors):
        if s.type == mujoco.mjtSensor.mjSENS_TOUCH:
            spec.delete(s)
    m = spec.compile()
    cad_fixed = robot_from_mujoco(m, name=floating.name, source=str(robot_name))
    if tuple(cad_fixed.body_names) != tuple(floating.body_names):
        raise IdentificationError(f"{robot_name}: the fixed-base model's bodies differ from the floating one's")
    pi = np.asarray(floating.inertial_params if parameters is None else parameters, np.float64)
    if pi.shape != np.shape(floating.inertial_params):
        raise IdentificationError(f"plant parameters must have shape {np.shape(floating.inertial_params)}, "
                                  f"got {pi.shape}")
    m = m.__copy__()
    for b, (mass, c, quat, inertia) in enumerate(mujoco_inertials_from_parameters(pi), start=1):
        m.body_mass[b], m.body_ipos[b], m.body_iquat[b], m.body_inertia[b] = mass, c, quat, inertia
    if base_pose is not None:
        m.body_pos[1] = np.asarray(base_pose[0], np.float64)
        q = np.asarray(base_pose[1], np.float64)
        m.body_quat[1] = q / np.linalg.norm(q)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    # the motors cancel the joint damping (as the closed loop's ideal actuation does); with the
    # damping in the model, MuJoCo's implicit damping would make the velocity update differ from
    # qacc by dt D / M (10 % on the light distal links), so differentiating the recorded
    # velocities would not give the accelerations the F/T readings belong to
    m.dof_damping[:] = 0.0
    # without damping (and with torque motors) MuJoCo's implicit integrators reduce to its
    # semi-implicit Euler: use that one, the simplest program to compile
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    d = mujoco.MjData(m)
    mujoco.mj_setConst(m, d)
    fixed_robot = robot_from_mujoco(m, name=floating.name, source=str(robot_name))
    mujoco.mj_kinematics(m, d)
    pose = (d.xpos[1].copy(), d.xquat[1].copy())
    return PolePlant(floating.name, m, mjx.put_model(m), floating.with_inertial_parameters(jnp.asarray(pi)),
                     fixed_robot, cad_fixed, pose, pi)


def _integrator(m):
    t = m.opt.integrator
    if t == mujoco.mjtIntegrator.mjINT_EULER:
        return mjx.euler
    if t == mujoco.mjtIntegrator.mjINT_RK4:
        return mjx.rungekutta4
    return mjx.implicit


@functools.lru_cache(maxsize=8)
def _rollout_fn(plant: PolePlant, n_records, record_every):
    """jit(vmap) of one rollout: ``(q0, a, b, lw, kp, kd, tau_ff) -> (q, qd, qacc, ft)`` per record.

    ``tau_ff`` (n_records, record_every, n) is the feed-forward of every plant step. The plant
    step appears once in the compiled program (an inner scan over ``record_every`` steps whose
    first output is kept)."""
    from wbc_jax.estimation import ft_from_mujoco

    m = plant.mjx_model
    integrate = _integrator(plant.mj_model)
    dt = float(plant.mj_model.opt.timestep)
    ft_robot = plant.fixed_robot

    def rollout(q0, a, b, lw, kp, kd, tau_ff):
        def reference(t):
            ph = t * lw
            s, c = jnp.sin(ph), jnp.cos(ph)
            return q0 + a @ (s / lw) - b @ (c / lw), a @ c + b @ s

        def step(d, inp):
            k, ff = inp
            q_r, qd_r = reference(k * dt)
            tau = ff + kp * (q_r - d.qpos) + kd * (qd_r - d.qvel)
            q, v = d.qpos, d.qvel
            d = mjx.forward(m, d.replace(ctrl=tau))
            d = mjx.sensor_acc(m, d)  # mjx.forward skips it when there are no constraint rows
            return integrate(m, d), (q, v, d.qacc, ft_from_mujoco(ft_robot, d))

        def record(d, inp):
            j, ff = inp
            d, recs = jax.lax.scan(step, d, (j * record_every + jnp.arange(record_every), ff))
            return d, jax.tree_util.tree_map(lambda x: x[0], recs)

        q_init, qd_init = reference(jnp.zeros((), q0.dtype))
        d0 = mjx.make_data(m).replace(qpos=q_init, qvel=qd_init)
        _, recs = jax.lax.scan(record, d0, (jnp.arange(n_records), tau_ff))
        return recs

    return jax.jit(jax.vmap(rollout, in_axes=(0, 0, 0, None, None, None, 0)))


@functools.lru_cache(maxsize=8)
def _feedforward_fn(plant: PolePlant):
    """jit(vmap over trajectories and steps) of the CAD model's inverse dynamics at the reference."""
    from wbc_jax import RobotState
    from wbc_jax.dynamics import inverse_dynamics

    cad = plant.cad_fixed

    def one(q, qd, qdd):
        z = jnp.zeros(3, q.dtype)
        s = RobotState(z, jnp.array([1.0, 0, 0, 0], q.dtype), q, jnp.zeros(6, q.dtype), qd)
        return inverse_dynamics(cad, s, qdd)

    # trajectories one after the other (lax.map), the steps of each in one vmap: bounded memory
    return jax.jit(lambda q, qd, qdd: jax.lax.map(lambda x: jax.vmap(one)(*x), (q, qd, qdd)))


@functools.lru_cache(maxsize=1)
def _id_fn():
    from wbc_jax.dynamics import inverse_dynamics

    return jax.jit(jax.vmap(inverse_dynamics, in_axes=(None, 0, 0)))


def _over_torque_limits(plant: PolePlant, tau_ff) -> list:
    """``"excitation k, joint: |tau| T > limit L N m"`` for every trajectory and joint of
    ``tau_ff`` (B, T, n) above the plant's actuator limits (:func:`wbc_jax.control.qp_tsid.torque_limits`)."""
    from wbc_jax.control.qp_tsid import torque_limits

    lim = torque_limits(plant.fixed_robot)
    peak = np.abs(tau_ff).max(1)  # (B, n)
    return [f"excitation {k}, {plant.fixed_robot.joint_names[j]}: |tau| {peak[k, j]:.1f} > limit {lim[j]:g} N m"
            for k, j in zip(*np.nonzero(peak > lim))]


def within_torque_limits(plant: PolePlant, excitations, duration, shrink=0.8, max_rounds=20) -> list:
    """The excitations, each joint's harmonics of a trajectory shrunk by ``shrink`` (offsets
    kept) until the CAD model's feed-forward torque of :func:`simulate_excitation` over
    ``duration`` stays within the plant's actuator limits (the real robot's motors: its torque
    limits of the description); an excitation already within them is returned unchanged.
    ``IdentificationError`` if ``max_rounds`` do not suffice."""
    ex = list(excitations)
    fixed = plant.fixed_robot
    order = [ex[0].joint_names.index(j) for j in fixed.joint_names]
    back = [fixed.joint_names.index(j) for j in ex[0].joint_names]
    from wbc_jax.control.qp_tsid import torque_limits

    lim = torque_limits(fixed)
    t = np.arange(int(round(duration / float(plant.mj_model.opt.timestep)))) * float(plant.mj_model.opt.timestep)
    ff = _feedforward_fn(plant)
    for _ in range(max_rounds):
        refs = [e.evaluate(t) for e in ex]
        qr, qdr, qddr = (jnp.asarray(np.stack([r[i][:, order] for r in refs])) for i in range(3))
        peak = np.abs(np.asarray(ff(qr, qdr, qddr))).max(1)[:, back]  # (B, n) in the excitations' order
        over = peak > np.asarray(lim)[back]
        if not over.any():
            return ex
        ex = [dataclasses.replace(e, a=np.where(o[:, None], shrink * e.a, e.a), b=np.where(o[:, None], shrink * e.b, e.b))
              for e, o in zip(ex, over)]
    raise IdentificationError(f"within_torque_limits: the excitations still exceed the torque limits after {max_rounds} "
                              f"rounds: {_over_torque_limits(plant, np.asarray(ff(qr, qdr, qddr)))[:4]}")


def simulate_excitation(plant: PolePlant, excitations, duration, record_every=10, omega=30.0, gap=1.0):
    """Run a batch of excitations on the pole plant in MJX and return the dataset.

    Args:
      plant: :func:`pole_plant`.
      excitations: a sequence of :class:`FourierExcitation` with the same harmonics and
        frequency (one trajectory each, simulated in one batched call).
      duration: s, of each trajectory (from t = 0, starting on the reference).
      record_every: plant steps between recorded samples (the plant's time step is the
        model's, 1 ms for the iCub: 10 records at 100 Hz).
      omega: rad/s, bandwidth of the PD (``kp = omega^2 M_ii``, ``kd = 2 omega M_ii`` with the
        CAD mass-matrix diagonal at the first reference).
      gap: s added between trajectories in the dataset's ``time`` (so that differentiating
        ``time`` never crosses from one trajectory to the next, see
        :func:`identification.inertial.joint_accelerations_from_time`).

    Returns:
      :class:`identification.inertial.InertialDataset` (noise-free; :func:`add_noise`).
    """
    from identification.inertial import InertialDataset
    from wbc_jax import RobotState
    from wbc_jax.dynamics import mass_matrix

    ex = list(excitations)
    if not ex:
        raise IdentificationError("simulate_excitation needs at least one excitation")
    L, f = ex[0].n_harmonics, ex[0].frequency
    if any(e.n_harmonics != L or e.frequency != f for e in ex):
        raise IdentificationError("all excitations of a batch must have the same harmonics and frequency")
    fixed = plant.fixed_robot
    order = [ex[0].joint_names.index(j) for j in fixed.joint_names]
    q0 = jnp.asarray(np.stack([e.q0[order] for e in ex]))
    a = jnp.asarray(np.stack([e.a[order] for e in ex]))
    b = jnp.asarray(np.stack([e.b[order] for e in ex]))
    lw = jnp.asarray(2 * np.pi * f * np.arange(1, L + 1))
    dt = float(plant.mj_model.opt.timestep)
    n_steps = int(round(duration / dt))
    n_records = n_steps // record_every
    if n_records < 1:
        raise IdentificationError(f"duration {duration} s is shorter than one record ({record_every} steps of {dt} s)")
    z = jnp.zeros(3)
    s0 = RobotState(z, jnp.array([1.0, 0, 0, 0]), q0[0], jnp.zeros(6), jnp.zeros_like(q0[0]))
    Mdiag = jnp.diag(mass_matrix(plant.cad_fixed, s0))
    kp, kd = omega ** 2 * Mdiag, 2 * omega * Mdiag
    t_steps = np.arange(n_records * record_every) * dt
    refs = [e.evaluate(t_steps) for e in ex]
    qr, qdr, qddr = (jnp.asarray(np.stack([r[i][:, order] for r in refs])) for i in range(3))
    tau_ff = _feedforward_fn(plant)(qr, qdr, qddr)
    over = _over_torque_limits(plant, np.asarray(tau_ff))
    if over:
        raise IdentificationError("the excitations ask for more torque than the plant's actuators give (CAD model "
                                  "at the reference): " + "; ".join(over[:6]) + " (shrink them with "
                                  "identification.excitation.within_torque_limits)")
    tau_ff = tau_ff.reshape(len(ex), n_records, record_every, -1)
    q, v, qacc, ft = (np.asarray(x) for x in
                      _rollout_fn(plant, n_records, record_every)(q0, a, b, lw, kp, kd, tau_ff))
    B = len(ex)
    t_one = np.arange(n_records) * record_every * dt
    time = np.concatenate([t_one + k * (t_one[-1] + record_every * dt + gap) for k in range(B)])
    q, v, qacc, ft = (x.reshape((B * n_records,) + x.shape[2:]) for x in (q, v, qacc, ft))
    T = q.shape[0]
    pos, quat = (np.asarray(x, np.float64) for x in plant.base_pose)
    robot = plant.robot
    perm = [fixed.joint_names.index(j) for j in robot.joint_names]
    q, v, qacc = q[:, perm], v[:, perm], qacc[:, perm]
    states = RobotState(jnp.broadcast_to(jnp.asarray(pos), (T, 3)), jnp.broadcast_to(jnp.asarray(quat), (T, 4)),
                        jnp.asarray(q), jnp.zeros((T, 6)), jnp.asarray(v))
    nudot = jnp.concatenate([jnp.zeros((T, 6)), jnp.asarray(qacc)], 1)
    gen = np.asarray(_id_fn()(robot, states, nudot))
    ft_perm = [fixed.ft_sensor_names.index(s) for s in robot.ft_sensor_names]
    return InertialDataset(
        time=time, joint_names=tuple(robot.joint_names), joint_positions=q, joint_velocities=v,
        joint_accelerations=qacc, base_position=np.tile(pos, (T, 1)), base_quaternion=np.tile(quat, (T, 1)),
        base_velocity=np.zeros((T, 6)), base_acceleration=np.zeros((T, 6)), generalized_forces=gen,
        ft_sensor_names=tuple(robot.ft_sensor_names), ft_measurements=ft[:, ft_perm])


# --- noise -----------------------------------------------------------------------------------------

def add_noise(dataset, noise: NoiseModel = NoiseModel(), seed=0):
    """A copy of ``dataset`` with white Gaussian noise of ``noise`` on the joint positions,
    velocities, accelerations, F/T readings and generalized forces (the base state, from the
    pole, is left exact)."""
    rng = np.random.default_rng(seed)
    ds = dataset

    def noisy(x, std):
        if x is None:
            return None
        return x + np.asarray(std) * rng.standard_normal(np.shape(x))

    n = len(ds.joint_names)
    return dataclasses.replace(
        ds, joint_positions=noisy(ds.joint_positions, noise.joint_position),
        joint_velocities=noisy(ds.joint_velocities, noise.joint_velocity),
        joint_accelerations=noisy(ds.joint_accelerations, noise.joint_acceleration),
        ft_measurements=noisy(ds.ft_measurements, noise.ft_std()),
        generalized_forces=noisy(ds.generalized_forces, noise.generalized_force_std(n)))


def prescribed_motion_dataset(plant, excitations, duration, record_every=10, gap=1.0):
    """An F/T dataset of the pole ``plant`` moving exactly along ``excitations`` (no tracking
    controller, no compilation): joint positions, velocities and accelerations from the Fourier
    series, the F/T readings from MuJoCo C's inverse dynamics (``mj_inverse``) at each sample.
    Same layout as :func:`simulate_excitation` without the generalized forces."""
    from identification.inertial import InertialDataset
    from wbc_jax.estimation import ft_from_mujoco

    m, fixed, robot = plant.mj_model, plant.fixed_robot, plant.robot
    d = mujoco.MjData(m)
    dt = float(m.opt.timestep) * record_every
    n = int(round(duration / float(m.opt.timestep))) // record_every
    if n < 1:
        raise ValueError(f"duration {duration} s is shorter than one sample ({dt:g} s)")
    t_one = np.arange(n) * dt
    ft_order = [fixed.ft_sensor_names.index(s) for s in robot.ft_sensor_names]
    Q, QD, QDD, FT, T = [], [], [], [], []
    for k, e in enumerate(excitations):
        q, qd, qdd = (np.asarray(x) for x in e.evaluate(t_one))
        to_fixed = [e.joint_names.index(j) for j in fixed.joint_names]
        to_robot = [e.joint_names.index(j) for j in robot.joint_names]
        for i in range(n):
            d.qpos[:], d.qvel[:], d.qacc[:] = q[i, to_fixed], qd[i, to_fixed], qdd[i, to_fixed]
            mujoco.mj_inverse(m, d)
            FT.append(np.asarray(ft_from_mujoco(fixed, d))[ft_order])
        Q.append(q[:, to_robot]), QD.append(qd[:, to_robot]), QDD.append(qdd[:, to_robot])
        T.append(t_one + k * (t_one[-1] + dt + gap))
    N = n * len(excitations)
    pos, quat = (np.asarray(x, np.float64) for x in plant.base_pose)
    return InertialDataset(time=np.concatenate(T), joint_names=tuple(robot.joint_names),
                           joint_positions=np.concatenate(Q), joint_velocities=np.concatenate(QD),
                           joint_accelerations=np.concatenate(QDD), base_position=np.tile(pos, (N, 1)),
                           base_quaternion=np.tile(quat, (N, 1)), base_velocity=np.zeros((N, 6)),
                           base_acceleration=np.zeros((N, 6)), ft_sensor_names=tuple(robot.ft_sensor_names),
                           ft_measurements=np.stack(FT))
