"""The simulated robot: an MJX model of a generated scene, stepped by MJX's JAX implementation
or by MuJoCo Warp (:class:`PlantImpl`), and the ground truth read from it.

The plant has its own (true) model, contacts and joint damping; it takes joint torques (or
the voltages of :class:`wbc_jax.actuation.MotorActuation`) and is stepped at ``sim_dt`` by
:func:`wbc_jax.sim.rollout`. Its contact geoms are those of the robot description the model
was generated with (the feet's sole boxes, the hands' capsules).
"""

from __future__ import annotations

import copy
import dataclasses
import enum

import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from wbc_jax.errors import ModelError
from wbc_jax.robot.loading import description_fields


class PlantImpl(str, enum.Enum):
    """The MJX implementation that steps a plant (``mjx.put_model(..., impl=...)``). A ``str``
    enum: ``"jax"`` and ``"warp"`` are accepted wherever a member is."""

    JAX = "jax"  # MJX's JAX implementation: any backend, float32 or float64
    #: MuJoCo Warp through MJX's FFI: float32; NVIDIA GPUs, or the CPU through Warp's own
    #: compiler; needs the warp-lang package (the ``warp`` extra)
    WARP = "warp"

    def __str__(self):
        return self.value


#: The values of :class:`PlantImpl` (``"jax"``, ``"warp"``), e.g. for command-line choices.
PLANT_IMPLS = tuple(k.value for k in PlantImpl)


def plant_impl(value) -> PlantImpl:
    """``"jax"``/``"warp"`` or a :class:`PlantImpl` -> the member (``ValueError`` naming the
    choices otherwise)."""
    try:
        return PlantImpl(value)
    except ValueError:
        raise ValueError(f"plant impl {value!r}: one of {', '.join(PLANT_IMPLS)}") from None


def warp_unavailable() -> str | None:
    """Why the ``"warp"`` plant cannot be built here (``None``: it can)."""
    try:
        import warp  # noqa: F401
    except ImportError as e:
        return (f"the warp plant needs the warp-lang package (pip install 'wbc-jax[warp]'): {e}")
    return None


@dataclasses.dataclass(frozen=True)
class Plant:
    """The simulated robot: an MJX model of a generated scene, and what its sensors are.

    ``impl`` is the MJX implementation that steps it (:class:`PlantImpl`). A ``"warp"`` plant
    keeps every world's contacts in one pool shared by the worlds of a ``vmap``: its data are
    sized for ``worlds`` rollouts per vmapped call (:func:`plant_for_worlds`), ``contacts`` and
    ``constraints`` per world (twice the JAX implementation's static counts). A rollout that
    would have needed more sets MuJoCo Warp's overflow flag, which the rollout logs as
    ``plant_overflow``."""

    mjx_model: object
    mj_model: object
    foot_geoms: tuple  # geom ids of the two sole boxes (left, right foot contact)
    arm_geoms: tuple  # per hand contact (left, right): the geom ids of its geoms (-1: absent)
    sole_sites: tuple  # site ids of the two foot contacts
    impl: PlantImpl = PlantImpl.JAX
    worlds: int = 1  # warp: rollouts per vmapped plant call the data are sized for
    contacts: int = 0  # warp: contacts per world
    constraints: int = 0  # warp: constraint rows per world


def _contact_ids(mj_model):
    """``(foot_geoms, arm_geoms, sole_sites)`` of the model's described contacts (two feet; the
    hands' geoms where the description has hand contacts, else none)."""
    contacts, _ = description_fields(mj_model)
    feet = [c for c in contacts if c.kind == "foot"]
    hands = [c for c in contacts if c.kind == "hand"]
    if len(feet) != 2 or not all(c.geoms for c in feet):
        raise ModelError("the plant needs a model generated with a robot description that has two foot contacts "
                         f"with a sole box each; this model has {[c.name for c in feet]} (regenerate it: "
                         "wbc-jax models build)")
    gid = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    sid = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
    sites = tuple(sid(c.name) for c in feet)
    if min(sites) < 0:
        raise ModelError(f"the model lacks the foot contact sites {[c.name for c in feet]}")
    arms = tuple(tuple(gid(g) for g in c.geoms) for c in hands) if len(hands) == 2 else ()
    return (gid(feet[0].geoms[0]), gid(feet[1].geoms[0])), arms, np.asarray(sites)


def _static_sizes(mj_model):
    """Contacts and constraint rows per world of MJX's JAX implementation (static: every
    possible contact of every colliding geom pair, every limited joint)."""
    d = mjx.make_data(mjx.put_model(mj_model, impl="jax"))
    return int(d._impl.contact.dist.shape[0]), int(d._impl.efc_J.shape[0])


def make_plant(mj_model, impl: PlantImpl | str = PlantImpl.JAX, worlds: int = 1) -> Plant:
    """The plant of a generated scene's ``mujoco.MjModel``, stepped by MJX's ``impl``
    (:class:`PlantImpl` or its value; ``WARP`` sized for ``worlds`` rollouts per vmapped call).
    ``ValueError`` for another ``impl``; ``RuntimeError`` saying what to install when
    ``WARP`` is asked for without ``warp-lang``."""
    impl = plant_impl(impl)
    feet, arms, sites = _contact_ids(mj_model)
    if impl is PlantImpl.JAX:
        return Plant(mjx.put_model(mj_model, impl="jax"), mj_model, feet, arms, sites)
    why = warp_unavailable()
    if why:
        raise RuntimeError(why)
    import warp

    # warnings (overflows, say) stay; no banner and no line per kernel module loaded
    warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)
    ncon, nefc = _static_sizes(mj_model)
    # MuJoCo Warp's collision functions can write more candidate contacts than MuJoCo's (a box
    # on a plane: seen 8 where MJX's JAX implementation has 4), so twice the static counts
    plant = Plant(mjx.put_model(mj_model, impl="warp"), mj_model, feet, arms, sites, impl=PlantImpl.WARP,
                  contacts=max(2 * ncon, 1), constraints=max(2 * nefc, 1))
    return plant_for_worlds(plant, worlds)


def plant_for_worlds(plant: Plant, worlds: int) -> Plant:
    """``plant`` with its data sized for ``worlds`` rollouts per vmapped call (``"warp"``; the
    ``"jax"`` plant needs no sizing and is returned as it is)."""
    if plant.impl != "warp":
        return plant
    if int(worlds) < 1:
        raise ValueError(f"worlds must be at least 1, got {worlds}")
    return dataclasses.replace(plant, worlds=int(worlds))


def plant_data(plant: Plant):
    """The plant's initial ``mjx.Data`` (one world; ``qpos`` the model's ``qpos0``)."""
    if plant.impl == "warp":
        return mjx.make_data(plant.mj_model, impl="warp", naconmax=plant.contacts * plant.worlds,
                             njmax=plant.constraints)
    return mjx.make_data(plant.mjx_model)


def plant_overflow(plant: Plant, d):
    """() bool: the step of ``d`` ran out of contact or constraint slots (``"warp"``; always
    False for ``"jax"``, whose slots are static). MuJoCo Warp's overflow flags also say when
    its solver stopped at its iteration limit; that is a solver setting (``solver_iterations``),
    not lost physics, and is not counted."""
    if plant.impl == "warp":
        from mujoco.mjx.third_party.mujoco_warp import OverflowType

        slots = int(OverflowType.ALL) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
        return jnp.any((d._impl.overflow & slots) != 0)
    return jnp.zeros((), bool)


def feet_only_contacts(plant: Plant) -> Plant:
    """``plant`` with the hand contacts' collision geoms (e.g. forearm and hand capsules) taken out of collision
    (``contype = conaffinity = 0``), so that only the soles touch the ground. On flat ground in
    double support the arms never reach it before the base has dropped by the fall criterion,
    and the step has half the contacts (8 instead of 16) and 64 constraint rows instead of 96; the
    arms' touch sensors then read 0. A copy: ``plant`` is unchanged."""
    m = copy.deepcopy(plant.mj_model)
    for pair in plant.arm_geoms:
        for g in pair:
            if g >= 0:
                m.geom_contype[g] = 0
                m.geom_conaffinity[g] = 0
    return make_plant(m, plant.impl, plant.worlds)


def contact_wrenches(plant: Plant, d, groups):
    """True contact wrenches (len(groups), 6) on groups of robot geoms, ``[force; torque about the
    world origin]``, from the plant's contact forces (ground truth for the metrics only).

    All contacts at once: MJX's contact layout (constraint addresses, dimensions) is static, so
    the forces of each contact dimension are one gather, and each group's total one product."""
    if plant.impl == "warp":
        return _body_wrenches(plant, d, groups)
    m = plant.mjx_model
    con = d._impl.contact
    dtype = d.qpos.dtype
    active = np.asarray(con.efc_address) >= 0
    parts = [mjx._src.support.contact_force_dim(m, d, int(dim)) for dim in np.unique(np.asarray(con.dim)[active])]
    if not parts:
        return jnp.zeros((len(groups), 6), dtype)
    f = jnp.concatenate([p[0][:, :3] for p in parts])  # contact frame: normal, tangents
    idx = np.concatenate([p[1] for p in parts])
    fw = jnp.einsum("nk,nkj->nj", f, con.frame[idx])  # world axes (MuJoCo: the force on geom2)
    w = jnp.concatenate([fw, jnp.cross(con.pos[idx], fw)], -1)
    g1, g2 = con.geom1[idx], con.geom2[idx]
    sign = jnp.stack([jnp.where(jnp.isin(g2, jnp.asarray(g)), 1.0, jnp.where(jnp.isin(g1, jnp.asarray(g)), -1.0, 0.0))
                      for g in groups]).astype(dtype)
    return sign @ w


def _body_wrenches(plant: Plant, d, groups):
    """:func:`contact_wrenches` from the external wrenches on the geoms' bodies (``cfrc_ext``,
    which the F/T sensors make MuJoCo compute): the warp plant's contacts sit in a pool shared by
    the worlds of a vmap, its bodies' wrenches are per world. The same as the contact sum when
    the group's bodies touch nothing else and get no applied wrench (the soles and the arms'
    capsules; the pushes act on the base)."""
    m = plant.mj_model
    cfrc = d._impl.cfrc_ext  # per body: [torque; force] about the tree's subtree CoM, world axes
    out = []
    for grp in groups:
        bodies = np.unique([int(m.geom_bodyid[g]) for g in grp if g >= 0]).astype(np.int32)
        if bodies.size == 0:
            out.append(jnp.zeros(6, d.qpos.dtype))
            continue
        c = cfrc[bodies]
        f = c[:, 3:]
        tau = c[:, :3] + jnp.cross(d.subtree_com[np.asarray(m.body_rootid)[bodies]], f)
        out.append(jnp.concatenate([f.sum(0), tau.sum(0)]))
    return jnp.stack(out)


