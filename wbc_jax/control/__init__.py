"""Whole-body control (Nori et al. 2015, sections 3.4 and 4.1-4.3).

* :mod:`~wbc_jax.control.momentum`: the centroidal-momentum rate reference ``Hdot*`` (eq. 13)
  and the sinusoidal CoM reference of the experiments (eq. 18).
* :mod:`~wbc_jax.control.distribution`: the centroidal wrench map ``C_Si`` (eq. 15), the
  contact-force distribution ``f* = argmin ||f - f0||_W s.t. C f + f_g = Hdot*`` (eq. 16-17),
  with optional extra equalities (regulated arm forces ``w_ra = w_d``), and the foot contact
  frames at the centre of the largest inscribed circle of the sole (section 4.3).
* :mod:`~wbc_jax.control.tsid`: prioritized task-space inverse dynamics, force task first and
  motion tasks in its null space (eq. 8, 10-11), by a null-space-projection recursion.
* :mod:`~wbc_jax.control.fsm`: the task-sequencing state machine S1-S5 (section 4.2).
* :mod:`~wbc_jax.control.qp`: a batched, differentiable dense QP solver (primal-dual interior
  point, fixed iteration count, warm start, solved/infeasible/iteration-limit/bad-input status).
* :mod:`~wbc_jax.control.qp_tsid`: the TSID with friction cones, CoP, unilaterality and torque
  limits as hard constraints, one QP per control step (import the module).
* :mod:`~wbc_jax.control.controller`: the whole-body controller of any robot whose
  description has two feet (and two hands for the four-contact task set):
  :class:`Controller` (``init``, ``step``: one control period per call) with its static
  :class:`ControllerConfig`, traced :class:`ControllerParams` (:func:`default_params`), its
  input :class:`Observation`, memory :class:`ControllerState` and output
  :class:`ControllerLog`.

Every function is written for one robot, has no ``jit`` inside, branches on traced values
only through ``jnp.where``; batch with ``jax.vmap`` and compile with ``jax.jit``. Numerical
failure inside ``jit`` is reported by an ``ok`` flag with a finite fallback, never NaN.
"""

from wbc_jax.errors import WbcError


class ControlError(WbcError, ValueError):
    """An inconsistent controller set-up (task set, contacts, gains), detected on the host."""


from wbc_jax.control.momentum import MomentumGains, com_sinusoid, momentum_rate_reference  # noqa: E402,F401
from wbc_jax.control.distribution import (DistributionResult, centroidal_wrench_map,  # noqa: E402,F401
                                          distribute_forces, foot_contact_frames, wrenches_to_world)
from wbc_jax.control.tsid import TSIDResult, prioritized_tsid  # noqa: E402,F401
from wbc_jax.control.fsm import (ALL_STATES, CONTACT_ORDER, S1, S2, S3, S4, S5, ActiveTasks,  # noqa: E402,F401
                                 active_tasks, check_task_set, contact_mask, fsm_step)
from wbc_jax.control.controller import (Controller, ControllerConfig, ControllerKind, ControllerLog,  # noqa: E402,F401
                                        ControllerParams, ControllerState, Observation, default_params,
                                        sole_polygons)
