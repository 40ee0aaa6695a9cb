"""Task sequencing by contact: the finite state machine S1-S5 (Nori et al. 2015, section 4.2).

States are traced integers ``S1 = 1`` ... ``S5 = 5`` (so a batch of robots, each in its own
state, is an int array under ``jax.vmap``). Active tasks per state (section 4.2):

=====  =====================================  ======================================
state  tasks                                  contacts whose wrench is controlled
=====  =====================================  ======================================
S1     T^q                                    none (posture only)
S2     T_w^lf, T_w^rf, T^q                    feet
S3     T_w^ra + S2                            right arm, feet
S4     T_w^la + S2                            left arm, feet
S5     T_w^ra, T_w^la + S2                    both arms, feet
=====  =====================================  ======================================

Transitions: ``S1 -> S2`` when ``t >= t_switch`` (the paper's ``t_1``); from S2 a contact on
the right arm (``C_ra`` not empty) leads to S3, on the left arm to S4, on both to S5;
``S3 -> S5`` on a left-arm contact, ``S4 -> S5`` on a right-arm contact; S5 is final. One
transition per step. The paper describes no transition back on a lost contact, nor one out
of S1 other than the timer, and none is added here.

Contact order: the stacked wrench vector of eq. 14 lists the contacts as
:data:`CONTACT_ORDER` ``= ("right_arm", "left_arm", "right_foot", "left_foot")``;
:func:`contact_mask` gives the (4,) mask of the contacts whose wrench task is active in that
order (inactive entries get a zero wrench in :func:`wbc_jax.control.distribute_forces`).
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple

import jax.numpy as jnp

from wbc_jax.control import ControlError

__all__ = ["S1", "S2", "S3", "S4", "S5", "ALL_STATES", "CONTACT_ORDER", "ActiveTasks", "fsm_step",
           "active_tasks", "contact_mask", "check_task_set"]

S1, S2, S3, S4, S5 = 1, 2, 3, 4, 5
ALL_STATES = (S1, S2, S3, S4, S5)
CONTACT_ORDER = ("right_arm", "left_arm", "right_foot", "left_foot")
_TASK_NAME = {"right_arm": "T_w^ra", "left_arm": "T_w^la", "right_foot": "T_w^rf", "left_foot": "T_w^lf"}


def fsm_step(state, t, t_switch, contact_ra, contact_la):
    """The next state (int32 ()), from ``state`` (int () in 1..5), time ``t`` (), the switching
    time ``t_switch`` () and the tactile contact flags ``contact_ra``, ``contact_la`` (bool ():
    ``C_ra``/``C_la`` not empty). Traced throughout (``jnp.where``); an out-of-range state is
    kept as is."""
    state = jnp.asarray(state).astype(jnp.int32)
    ra, la = jnp.asarray(contact_ra).astype(bool), jnp.asarray(contact_la).astype(bool)
    from_s1 = jnp.where(jnp.asarray(t) >= jnp.asarray(t_switch), S2, S1)
    from_s2 = jnp.where(ra & la, S5, jnp.where(ra, S3, jnp.where(la, S4, S2)))
    from_s3 = jnp.where(la, S5, S3)
    from_s4 = jnp.where(ra, S5, S4)
    nxt = jnp.select([state == S1, state == S2, state == S3, state == S4], [from_s1, from_s2, from_s3, from_s4],
                     default=state)
    return nxt.astype(jnp.int32)


class ActiveTasks(NamedTuple):
    """Which tasks are active (bool () each, traced): the two foot wrench tasks (``feet``),
    the arm wrench tasks, the postural task."""

    feet: Any
    right_arm: Any
    left_arm: Any
    posture: Any


def active_tasks(state) -> ActiveTasks:
    """The task set of ``state`` (int () in 1..5), section 4.2. The postural task is always on;
    out-of-range states have only the postural task.

    In S1 no contact wrench is controlled; whether the feet still enter the controller as
    contact constraints (eq. 8c) is the caller's choice (the paper runs S1 before torque
    control is switched on).
    """
    s = jnp.asarray(state)
    feet = (s >= S2) & (s <= S5)
    right = (s == S3) | (s == S5)
    left = (s == S4) | (s == S5)
    return ActiveTasks(feet, right, left, jnp.ones_like(feet))


def contact_mask(state):
    """(4,) bool: the contacts of :data:`CONTACT_ORDER` whose wrench task is active (eq. 14)."""
    a = active_tasks(state)
    return jnp.stack([a.right_arm, a.left_arm, a.feet, a.feet])


def _required(state: int) -> tuple:
    return {S1: (), S2: ("right_foot", "left_foot"), S3: ("right_arm", "right_foot", "left_foot"),
            S4: ("left_arm", "right_foot", "left_foot"),
            S5: ("right_arm", "left_arm", "right_foot", "left_foot")}[state]


def check_task_set(contacts: Mapping[str, Any], robot=None, states=ALL_STATES, posture_joints=None) -> tuple:
    """Check on the host that a task set can serve the given FSM states; raise otherwise.

    contacts: ``{role: frame name or None}`` with roles among :data:`CONTACT_ORDER`
      (``None`` or a missing role: that contact is not defined).
    robot: optional :class:`wbc_jax.Robot`; every frame must then exist in it
      (:class:`wbc_jax.errors.UnknownNameError` otherwise).
    states: the states the controller may visit (default all five).
    posture_joints: optional number of rows of the postural task; must equal
      ``robot.n_joints`` when both are given.

    Raises :class:`wbc_jax.control.ControlError` for an unknown role or state, a state whose
    wrench tasks need a contact that is not defined (naming the state, the task and the
    contact), or one frame used by two contacts. Returns the frame names in
    :data:`CONTACT_ORDER` (``None`` where undefined), the order of eq. 14.
    """
    contacts = dict(contacts)
    unknown = sorted(set(contacts) - set(CONTACT_ORDER))
    if unknown:
        raise ControlError(f"unknown contact role(s) {unknown}; the roles are {list(CONTACT_ORDER)}")
    frames = tuple(contacts.get(r) for r in CONTACT_ORDER)
    for role, fr in zip(CONTACT_ORDER, frames):
        if fr is not None and not isinstance(fr, str):
            raise ControlError(f"contact {role!r} must be a frame name (str) or None, got {fr!r}")
    states = tuple(states)
    for s in states:
        if isinstance(s, bool) or not isinstance(s, int) or s not in ALL_STATES:
            raise ControlError(f"unknown FSM state {s!r}; the states are S1..S5 = 1..5")
    for s in states:
        for role in _required(s):
            if contacts.get(role) is None:
                defined = {r: f for r, f in contacts.items() if f is not None}
                raise ControlError(f"state S{s} activates the wrench task {_TASK_NAME[role]} but no {role!r} contact "
                                   f"is defined (defined contacts: {defined})")
    used = [f for f in frames if f is not None]
    dup = sorted({f for f in used if used.count(f) > 1})
    if dup:
        raise ControlError(f"frame(s) {dup} used by more than one contact")
    if robot is not None:
        for f in used:
            robot.frame_id(f)  # raises UnknownNameError with the robot's frame names
        if posture_joints is not None and int(posture_joints) != robot.n_joints:
            raise ControlError(f"the postural task has {posture_joints} rows but robot {robot.name!r} has "
                               f"{robot.n_joints} joints")
    return frames
