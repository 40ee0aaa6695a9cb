"""The partition of a robot's body tree induced by its F/T sensors (paper Fig. 3).

Cutting the tree at every F/T sensor joint leaves sub-trees, each an articulated body whose
Newton-Euler equations involve only its own links, the wrenches the sensors on its border
measure, and the contact wrenches acting on it. For the iCub this gives seven: the base
(pelvis, torso, head, shoulders), two thigh/shank segments, two feet and two arm sides.
Computed from the model, never listed by hand. Host-side, static.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class SubtreePartition:
    names: tuple  # name of each sub-tree = name of its root body
    roots: np.ndarray  # (n_sub,) MuJoCo body id of each sub-tree root
    body_subtree: np.ndarray  # (nbody,) sub-tree index of each body (-1 for the world)
    # ft_child_side[s] / ft_parent_side[s]: sub-tree on each side of F/T sensor s
    ft_child_side: np.ndarray
    ft_parent_side: np.ndarray
    ft_child_body: np.ndarray  # (n_ft,) body id of the child side
    ft_parent_body: np.ndarray
    descendants: np.ndarray  # (nbody, nbody) D[b, i] = 1 if i is b or below b

    @property
    def n(self) -> int:
        return len(self.names)

    def members(self, k: int) -> np.ndarray:
        return np.nonzero(self.body_subtree == k)[0]


@functools.lru_cache(maxsize=None)
def _partition(info) -> SubtreePartition:
    m = info.mj_model
    name = lambda b: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)  # noqa: E731
    body_id = {name(b): b for b in range(m.nbody)}
    child_bodies = {body_id[s.child_body] for s in info.ft_sensors}
    roots = [info.root_body] + sorted(child_bodies)
    sub = -np.ones(m.nbody, dtype=int)
    for b in range(1, m.nbody):
        x = b
        while x not in roots:
            x = m.body_parentid[x]
        sub[b] = roots.index(x)
    D = info.descendants
    cb = np.array([body_id[s.child_body] for s in info.ft_sensors], dtype=int)
    pb = np.array([body_id[s.parent_body] for s in info.ft_sensors], dtype=int)
    return SubtreePartition(tuple(name(r) for r in roots), np.asarray(roots), sub, sub[cb] if len(cb) else cb,
                            sub[pb] if len(pb) else pb, cb, pb, D)


def subtree_partition(robot) -> SubtreePartition:
    """The F/T-sensor partition of ``robot`` (cached per robot model)."""
    return _partition(robot.info)
