"""Closed-loop rollouts: the plant (MJX or MuJoCo Warp) at ``sim_dt``, the whole-body
controller (:class:`wbc_jax.control.Controller`) at ``control_dt``, an actuation layer between
them, as one ``lax.scan``.

* **Plant** (:mod:`wbc_jax.sim.plant`): MJX stepping a generated scene at ``sim_dt`` (1 kHz by
  default), with its own (true) model, contacts and joint damping.
* **Sensors** (:mod:`wbc_jax.sim.sensors`, all the controller sees): joint encoders, the base
  pose and velocity (what an IMU-based base estimator provides; taken from the plant here),
  the F/T sensors (MuJoCo force/torque sensors, URDF convention, optional noise and bias) and
  the skin flags of the hand contacts.
* **Controller** at ``control_dt`` (100 Hz as in the paper), with its *own* ``Robot`` model.
* **Actuation** (:class:`wbc_jax.actuation.ActuationLayer`): :class:`~wbc_jax.actuation.IdealActuation`
  (the default; a bare callback such as :func:`~wbc_jax.actuation.ideal_actuation` is wrapped
  in it) or :class:`~wbc_jax.actuation.MotorActuation` (the motor model of eq. 3-6).

The whole rollout is one ``lax.scan`` over control steps with an inner scan over plant steps,
``vmap``-able over robots and parameters. Its first iteration evaluates the initial state with
the plant step itself (integration undone), so that a compiled rollout holds MJX's forward
pass once.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from wbc_jax._precision import full_float32_matmuls
from wbc_jax.actuation.layer import ActuationInputs, IdealActuation, ideal_actuation
from wbc_jax.control import fsm as FSM
from wbc_jax.control.controller import Controller, ControllerConfig, ControllerParams, Observation
from wbc_jax.progress import scan_tick
from wbc_jax.robot.state import RobotState
from wbc_jax.sim.plant import Plant, contact_wrenches, plant_data, plant_overflow
from wbc_jax.sim.sensors import sense


@dataclasses.dataclass(frozen=True)
class LoopConfig(ControllerConfig):
    """Static settings of a rollout: the controller's (:class:`wbc_jax.control.ControllerConfig`)
    and the loop's duration and plant step."""

    duration: float = 10.0  # s simulated
    sim_dt: float = 0.001  # s, the plant step

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.sim_dt))

    @property
    def n_control(self) -> int:
        return int(round(self.duration / self.control_dt))


PARK_HEIGHT = 10.0  # m: a stopped rollout's plant is parked this far above its initial posture


@full_float32_matmuls
def rollout(robot, plant: Plant, params: ControllerParams, cfg: LoopConfig, qpos0, key,
            actuation=ideal_actuation, sole_centres=None, arm_points=None, *, reducer=None, disturbance=None,
            ft_bias=None, with_logs=False):
    """Simulate ``cfg.duration`` seconds; returns per-control-step logs (arrays, time first).

    ``actuation``: an actuation layer (:class:`IdealActuation`, :class:`MotorActuation`) or a
    bare callback ``fn(plant_m, tau, qvel) -> ctrl`` (wrapped in :class:`IdealActuation`).

    Logs of every layer, besides the controller's: ``tau`` (n,) the desired joint torques
    ``tau_d`` (N m) sent to the actuation layer; ``tau_applied`` (n,) the plant's true joint
    torque (MuJoCo ``qfrc_actuator + qfrc_passive`` at the joints: motor torque net of the
    joint damping, after the actuators' range clipping) averaged over the period's plant steps;
    ``tau_applied_at_sample`` (n,) the same at the instant of the F/T readings the controller
    used (the previous period's last plant step; zero torque at step 0). A
    :class:`MotorActuation` adds ``tau_hat`` (n,) the estimate, ``voltage`` (n,) the command
    (PWM duty), ``estimate_ok``, ``actuation_ok`` (flags of its fallback), ``torque_integral``
    (n,) the PI state after the step (N m s, motor side), ``nudot_estimator`` (nv,) the
    acceleration the estimator used, ``nudot_plant`` (nv,) the plant's at the sample,
    ``qpos_sample`` (7 + n,) the MuJoCo ``qpos`` and ``qdot_sample`` (n,) the joint velocities at
    the sample. ``qpos`` (nq,) is the plant's MuJoCo ``qpos`` at the end of each control period
    (what :mod:`wbc_jax.render` replays, with the contact wrenches of the same instant).

    Options for batched studies (the sweeps of ``experiments/sweep.py``), all default off:

    * ``reducer``: an object with ``init()`` -> a pytree, ``update(acc, log)`` -> the updated
      pytree (called once per control step with that step's log dict, the same keys as
      above) and ``finalize(acc)`` -> the result; the rollout then returns ``finalize`` of the
      running reduction instead of the stacked logs, so nothing per step is kept in memory
      (the reduction lives in the scan carry). A reducer whose ``stops`` attribute is true
      also has ``halted(acc)`` -> a boolean: from the control period after the one that made it
      true, the rollout stops simulating: its plant steps start from a parked state
      (:data:`PARK_HEIGHT` above the initial posture, at rest, zero control, no disturbance;
      no contact and no active constraint, so a batched constraint solver, which iterates
      until its slowest problem has converged, is not held up by it), its controller starts
      every period from its initial state (so that a fallen robot's diverged controller state,
      non-finite or far outside what the controller was made for, does not hold up the batched
      iterative parts of the other rows' control steps) and ``update`` is no
      longer applied (e.g. the sweeps' ``MetricsReducer`` with
      ``stop_at_fall``: a fallen robot stops at its fall). ``stops`` may also be a traced
      boolean (a ``vmap``-ed row of them): one compiled rollout then serves rows that stop and
      rows that do not (a row whose flag is false runs as without ``stops``);
    * ``with_logs`` (with a ``reducer``): return ``(finalize(...), logs)``, the reduction and
      the stacked per-step logs of the same rollout (for checking a reduction against its logs,
      or looking into one row of a sweep); a stopped rollout's logs after its stop are those of
      the parked plant;
    * ``disturbance``: ``fn(plant_m, d) -> xfrc_applied`` (nbody, 6), the external wrenches
      (MuJoCo ``xfrc_applied``: world force and torque at each body's CoM) during the plant step
      that starts from ``d`` (``d.time`` is the simulated time), e.g. a push on the base;
    * ``ft_bias``: (6, 6) constant offsets added to the F/T readings (after the noise).
    """
    if with_logs and reducer is None:
        raise ValueError("rollout: with_logs returns a reducer's result beside the logs: give a reducer")
    prog = rollout_program(robot, plant, params, cfg, qpos0, key, actuation, sole_centres, arm_points,
                           reducer=reducer, disturbance=disturbance, ft_bias=ft_bias, with_logs=with_logs)
    carry, logs = jax.lax.scan(prog.step, prog.init, jnp.arange(prog.n_iters))
    logs = jax.tree_util.tree_map(lambda x: x[1:], logs)
    if reducer is not None:
        return (prog.result(carry), logs) if with_logs else prog.result(carry)
    return logs


class RolloutProgram(NamedTuple):
    """One rollout as the pieces of its ``lax.scan`` (what :func:`rollout` runs, and what
    :func:`wbc_jax.sim.recycle.recycled_rollouts` steps one control period at a time):
    ``carry = init``, then ``carry, log = step(carry, i)`` for ``i = 0 .. n_iters - 1``
    (iteration ``i`` runs the plant of control period ``i - 1`` and the controller of period
    ``i``; iteration 0 only evaluates the initial state, and its log row is not part of the
    rollout's), and with a reducer ``result(carry)`` is ``finalize`` of the reduction."""

    init: object
    step: Callable
    n_iters: int
    acc: Callable  # carry -> the reducer's running reduction
    with_acc: Callable  # (carry, acc) -> carry with that reduction
    result: Callable


def rollout_program(robot, plant: Plant, params: ControllerParams, cfg: LoopConfig, qpos0, key,
                    actuation=ideal_actuation, sole_centres=None, arm_points=None, *, reducer=None, disturbance=None,
                    ft_bias=None, with_logs=False) -> RolloutProgram:
    """The :class:`RolloutProgram` of :func:`rollout` with the same arguments (traced: call it
    inside the function that is compiled)."""
    if not hasattr(actuation, "command"):
        actuation = IdealActuation(actuation)
    sampled = bool(getattr(actuation, "uses_sample_state", False))
    m = plant.mjx_model
    # The initial data are not passed through mjx.forward here: the scan's first iteration
    # evaluates them with the plant step itself (see ``step``), so that the program holds one
    # copy of MJX's forward pass instead of two (a quarter of a closed loop's compilation).
    fdt = m.body_mass.dtype  # the data in the model's precision, whatever jax_enable_x64 says
    d0 = jax.tree_util.tree_map(lambda x: x.astype(fdt) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                                plant_data(plant)).replace(qpos=jnp.asarray(qpos0, fdt))
    state0 = RobotState.from_mujoco(robot, d0.qpos, d0.qvel)
    dtype = jnp.result_type(robot.inertial_params, d0.qpos)  # the controller's precision (that of its CoM)
    sole_centres = jnp.asarray(sole_centres if sole_centres is not None else np.zeros((2, 3)), dtype)
    arm_points = jnp.asarray(arm_points if arm_points is not None else np.zeros((2, 3)), dtype)
    controller = Controller(robot, sole_centres, arm_points, _controller_config(cfg))
    groups = [(g,) for g in plant.foot_geoms] + (list(plant.arm_geoms) if cfg.arms else [])
    nj = robot.n_joints
    frozen = ("qpos", "qvel", "act", "time", "qacc_warmstart")  # what mjx.step's integration writes

    def joint_torque(d):
        return (d.qfrc_actuator + d.qfrc_passive)[m.nv - nj:]

    stops = reducer_may_stop(reducer)  # False: no parking code at all
    park_qpos = d0.qpos.at[2].add(PARK_HEIGHT)

    def plant_step(d, command, first, halted):
        """One MJX step; with ``first`` (the scan's first iteration) the integration is undone
        and the inputs are zero, so the step is ``mjx.forward`` of the initial state; with
        ``halted`` (a stopped rollout) it starts from the parked state with zero inputs."""
        off = first
        if stops:
            d = d.replace(qpos=jnp.where(halted, park_qpos, d.qpos), qvel=jnp.where(halted, 0.0, d.qvel),
                          qacc_warmstart=jnp.where(halted, 0.0, d.qacc_warmstart))
            off = first | halted
        pre = (d.qpos, d.qvel)
        d_in = d.replace(ctrl=jnp.where(off, 0.0, actuation.plant(m, command, d.qvel)))
        if disturbance is not None:
            d_in = d_in.replace(xfrc_applied=jnp.where(off, 0.0, disturbance(m, d_in)))
        d = mjx.step(m, d_in)
        d = d.replace(**{f: jnp.where(first, getattr(d_in, f), getattr(d, f)) for f in frozen})
        return d, ((joint_torque(d), pre) if sampled else joint_torque(d))

    def observe(d, pre, obs):
        """The sensor snapshot at the instant of the F/T readings (the last plant step's
        start) and the plant's mixed acceleration there."""
        qpos, qvel = pre
        st = RobotState.from_mujoco(robot, qpos, qvel)
        R = st.base_rotation
        nudot = jnp.concatenate([d.qacc[:3], R @ d.qacc[3:6], d.qacc[6:]])
        return obs.replace(sample_state=st, sample_nudot=nudot)

    def plant_period(d, command, pre, first, halted):
        """The plant steps of one control period and the plant's half of the period's log."""
        d, out = jax.lax.scan(lambda dd, _: plant_step(dd, command, first, halted), d, None, length=cfg.substeps)
        if sampled:
            applied, pres = out
            pre = jax.tree_util.tree_map(lambda x: x[-1], pres)
        else:
            applied = out
        wc = contact_wrenches(plant, d, groups)
        log = dict(qpos=d.qpos, foot_wrench_world=wc[:2], arm_wrench_world=wc[2:], base_height=d.qpos[2],
                   sole_pos=d.site_xpos[plant.sole_sites], sole_rot=d.site_xmat[plant.sole_sites],
                   tau_applied=jnp.mean(applied, 0), plant_overflow=plant_overflow(plant, d))
        return d, pre, log

    def controller_period(d, ctl, pre, k):
        """Sensing, control and actuation command of control period ``k``, from the plant data
        ``d`` at its start; the controller's half of the period's log."""
        cstate, key, act_carry = ctl
        key, sub = jax.random.split(key)
        t = jnp.asarray(k * cfg.control_dt, dtype)  # the model's precision also under jax_enable_x64
        tau_at_sample = joint_torque(d)
        state, ft, skin = sense(robot, plant, d, sub, params.ft_noise)
        if ft_bias is not None:
            ft = ft + ft_bias
        tau, cstate, clog = controller.step(params, cstate, Observation(state, t, skin, ft))
        tau = jnp.where(jnp.all(jnp.isfinite(tau)), tau, 0.0)  # never NaN to the plant
        act = FSM.active_tasks(cstate.fsm)
        obs = ActuationInputs(state=state, ft=ft, arm_active=jnp.stack([act.left_arm, act.right_arm]))
        if sampled:
            obs = observe(d, pre, obs)
        command, act_carry, act_log = actuation.command(robot, act_carry, tau, obs, k, cfg)
        log = clog.as_dict()
        log.update(t=t, tau=tau, q=state.joint_positions, skin=skin, tau_applied_at_sample=tau_at_sample, **act_log)
        return (cstate, key, act_carry), command, log

    # Iteration i of the scan runs the plant steps of period i - 1 with the command carried from
    # iteration i - 1, then the controller of period i on the data they leave. Iteration 0's plant
    # steps only evaluate the initial state (``plant_step``), and its log row is dropped; the
    # controller of the extra last iteration is not applied.
    def step(carry, i):
        d, command, ctl, pre, acc, pending = carry
        first = i == 0
        halted = reducer_halted(reducer, acc) if stops else False
        d, pre, plant_log = plant_period(d, command, pre, first, halted)
        log = dict(pending, **plant_log)  # period i - 1
        scan_tick(i - 1)  # progress bars (a no-op unless one is active when the loop is traced)
        if stops:  # a stopped rollout's controller restarts from its initial state every period (see above)
            ctl = jax.tree_util.tree_map(lambda a, b: jnp.where(halted, a, b), ctl0, ctl)
        ctl, command, pending = controller_period(d, ctl, pre, i)
        if reducer is not None:
            keep = (first | halted) if stops else first
            acc = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), acc, reducer.update(acc, log))
            return (d, command, ctl, pre, acc, pending), (log if with_logs else None)
        return (d, command, ctl, pre, acc, pending), log

    pre0 = (d0.qpos, d0.qvel) if sampled else ()
    acc0 = reducer.init() if reducer is not None else ()
    cstate0 = controller.init(params, Observation(state0, jnp.zeros((), dtype), jnp.zeros(2, bool)))
    ctl0 = (cstate0, key, actuation.init(robot, state0))
    # the command and the controller's log of a period, as zeros of their shapes
    _, command0, pending0 = jax.tree_util.tree_map(
        lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(controller_period, d0, ctl0, pre0, 0))
    init = (d0, command0, ctl0, pre0, acc0, pending0)
    return RolloutProgram(init=init, step=step, n_iters=cfg.n_control + 1, acc=carry_acc, with_acc=carry_with_acc,
                          result=lambda c: reducer.finalize(carry_acc(c)) if reducer is not None else None)


def reducer_may_stop(reducer) -> bool:
    """Whether ``reducer`` can halt a rollout: its ``stops`` is ``True`` or a traced flag."""
    flag = getattr(reducer, "stops", False)
    return not isinstance(flag, (bool, np.bool_)) or bool(flag)


def reducer_halted(reducer, acc):
    """Traced: whether ``reducer`` halts the rollout at ``acc`` (its ``halted``, and with a traced
    ``stops`` flag only in the rows where the flag is true)."""
    if not reducer_may_stop(reducer):
        return jnp.zeros((), bool)
    flag = reducer.stops
    halted = reducer.halted(acc)
    return halted if isinstance(flag, (bool, np.bool_)) else halted & flag


def carry_acc(carry):
    """The reducer's running reduction in a :class:`RolloutProgram`'s carry."""
    return carry[4]


def carry_with_acc(carry, acc):
    """A :class:`RolloutProgram`'s carry with the running reduction ``acc``."""
    return carry[:4] + (acc,) + carry[5:]


def _controller_config(cfg: ControllerConfig) -> ControllerConfig:
    """The controller's part of a :class:`LoopConfig`."""
    return ControllerConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(ControllerConfig)})


# XLA:CPU options for short horizons, where compilation dominates: backend optimizations off
# (about 20 % less compilation of a closed loop on a CPU; the compiled loop runs slower)
FAST_COMPILE_OPTIONS = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def compile_and_run(fn, *args):
    """``(outputs, compile_s, run_s)`` of ``jax.jit(fn)(*args)``, compilation timed apart."""
    import time

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, t_compile, time.perf_counter() - t0
