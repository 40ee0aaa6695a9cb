"""Turn a URDF robot into an MJX-ready MJCF.

What the generator does, and why:

* **Free-floating base** (``floating_base=True``): a ``<freejoint>`` on the root link.
* **Movable joints** become hinges (revolute, continuous) or slides (prismatic) at the child
  link origin, axis in the child link frame, with the URDF limits, ``damping`` and
  ``friction`` (as MuJoCo ``frictionloss``). These two belong to the *plant*: the rigid-body
  quantities of :mod:`wbc_jax.dynamics` never include them.
* **Locked joints** (``locked_joints={name: value}``) are frozen at the given value and
  treated like fixed joints.
* **Static bodies are fused**: a link attached by a fixed joint merges into its parent body
  (masses, CoMs and inertias are combined exactly), except across ``split_joints`` (the F/T
  sensor joints are always split), whose two sides stay separate bodies so MuJoCo can
  measure the wrench between them.
* **Every URDF link becomes a site** with the link's name, so any link frame (soles, hands,
  skin patches, IMUs) is a frame of the robot after fusion.
* **F/T sensors**: each top-level ``<sensor type="force_torque">`` becomes a site
  ``ft/<name>`` on the child body at the *normalized* sensor frame, plus MuJoCo ``force`` and
  ``torque`` sensors ``<name>_force`` / ``<name>_torque``. Normalization of the URDF
  ``<frame>``: ``child`` -> the child link frame (the element's ``<origin>`` is then ignored,
  as in Gazebo); ``sensor`` -> the ``<origin>`` pose in the child link frame; ``parent`` -> the
  parent link frame. The URDF ``<measure_direction>`` is recorded in a custom text field
  ``ft:<name>`` and applied by :class:`wbc_jax.robot.FTSensor` (MuJoCo itself always reports
  the wrench exerted by the parent side on the child side).
* **Collision geometry** is whatever primitive ``geoms`` the caller passes (the generator,
  :mod:`wbc_jax.robot.generate`, makes them from a robot description); all robot geoms collide
  with the environment and never with each other.
* **Skin**: each ``skins`` capsule becomes a site and a MuJoCo ``touch`` sensor of the same
  name (the sum of normal contact forces inside it): a tactile skin's contact flag.
* **One torque actuator** (``<motor>``, gear 1, limited to the URDF effort or to
  ``effort_limits``) per movable joint.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from collections import defaultdict

import numpy as np

from wbc_jax.robot.urdf import MOVABLE_JOINT_TYPES, Joint, UrdfRobot
from wbc_jax.errors import ModelError, UnknownNameError
from wbc_jax.spatial.numpy_frames import Transform, axis_angle_to_matrix

ROBOT_COLLISION = {"contype": "1", "conaffinity": "0"}
ENV_COLLISION = {"contype": "0", "conaffinity": "1"}


@dataclasses.dataclass(frozen=True)
class GeomSpec:
    """A collision primitive attached to a URDF link, pose in that link's frame."""

    link: str
    type: str  # box | capsule | sphere | cylinder
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    fromto: tuple[float, ...] | None = None  # capsules: two end points in the link frame
    name: str | None = None
    friction: float = 1.0


@dataclasses.dataclass(frozen=True)
class MjcfOptions:
    floating_base: bool = True
    locked_joints: dict = dataclasses.field(default_factory=dict)
    split_joints: tuple[str, ...] = ()
    geoms: tuple[GeomSpec, ...] = ()
    extra_sites: dict = dataclasses.field(default_factory=dict)  # {name: (link, (x, y, z) in link)}
    skins: tuple[GeomSpec, ...] = ()  # capsule volumes -> a site and a MuJoCo touch sensor each
    timestep: float = 0.001
    integrator: str = "implicitfast"
    root_height: float = 0.0
    effort_limits: dict = dataclasses.field(default_factory=dict)  # {joint: N m}, replacing the URDF effort


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(v))


@dataclasses.dataclass
class _Body:
    link: str
    parent: str | None
    parent_H_body: Transform
    joint: Joint | None
    links: list = dataclasses.field(default_factory=list)  # (link name, body_H_link)


def fuse_tree(urdf: UrdfRobot, options: MjcfOptions) -> dict[str, _Body]:
    """Group URDF links into MuJoCo bodies (insertion order is a depth-first tree order)."""
    for name in options.locked_joints:
        if name not in urdf.joints:
            raise UnknownNameError("joint to lock", name, urdf.joints)
        if urdf.joints[name].type not in MOVABLE_JOINT_TYPES:
            raise ModelError(f"cannot lock joint {name!r}: it is {urdf.joints[name].type}, not movable")
    split = set(options.split_joints) | {s.joint for s in urdf.ft_sensors}
    for name in split:
        if name not in urdf.joints:
            raise UnknownNameError("joint to split", name, urdf.joints)
    bodies: dict[str, _Body] = {}
    root = urdf.root
    bodies[root] = _Body(root, None, Transform(np.eye(3), np.array([0.0, 0.0, options.root_height])), None)

    def visit(link: str, body: str, body_H_link: Transform):
        bodies[body].links.append((link, body_H_link))
        for j in urdf.child_joints(link):
            if j.type in MOVABLE_JOINT_TYPES and j.name not in options.locked_joints:
                bodies[j.child] = _Body(j.child, body, body_H_link @ j.origin, j)
                visit(j.child, j.child, Transform.identity())
            elif j.type == "fixed" and j.name in split:
                bodies[j.child] = _Body(j.child, body, body_H_link @ j.origin, None)
                visit(j.child, j.child, Transform.identity())
            else:
                motion = Transform.identity()
                if j.name in options.locked_joints:
                    q = float(options.locked_joints[j.name])
                    if j.type == "prismatic":
                        motion = Transform(np.eye(3), j.axis * q)
                    else:
                        motion = Transform(axis_angle_to_matrix(j.axis, q), np.zeros(3))
                visit(j.child, body, body_H_link @ j.origin @ motion)

    visit(root, root, Transform.identity())
    return bodies


def combined_inertial(urdf: UrdfRobot, body: _Body):
    """Mass, CoM (body frame) and inertia about the CoM (body axes) of the fused links."""
    items = []
    for link, T in body.links:
        inl = urdf.links[link].inertial
        if inl is None or inl.mass == 0.0:
            continue
        Tc = T @ inl.origin
        items.append((inl.mass, Tc.p, Tc.R @ inl.inertia @ Tc.R.T))
    if not items:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    m = sum(i[0] for i in items)
    c = sum(i[0] * i[1] for i in items) / m
    inertia = np.zeros((3, 3))
    for mi, ci, Ii in items:
        d = ci - c
        inertia += Ii + mi * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
    return m, c, inertia


def build_mjcf(urdf: UrdfRobot, options: MjcfOptions = MjcfOptions(), model_name: str | None = None) -> ET.Element:
    bodies = fuse_tree(urdf, options)
    owner = {link: (b.link, T) for b in bodies.values() for link, T in b.links}
    for g in options.geoms:
        if g.link not in owner:
            raise UnknownNameError("link for a collision geom", g.link, owner)
    for sname, (slink, _) in options.extra_sites.items():
        if slink not in owner:
            raise UnknownNameError(f"link for site {sname!r}", slink, owner)

    mj = ET.Element("mujoco", model=model_name or urdf.name)
    ET.SubElement(mj, "compiler", angle="radian", inertiafromgeom="false", autolimits="true", boundmass="0",
                  boundinertia="0")
    ET.SubElement(mj, "option", timestep=repr(options.timestep), integrator=options.integrator,
                  gravity="0 0 -9.81")
    default = ET.SubElement(mj, "default")
    ET.SubElement(default, "geom", **ROBOT_COLLISION, condim="3", group="3")
    ET.SubElement(default, "site", size="0.005", group="4")
    custom = ET.SubElement(mj, "custom")
    world = ET.SubElement(mj, "worldbody")

    elements: dict[str, ET.Element] = {}
    geoms_by_body = defaultdict(list)
    for g in options.geoms:
        geoms_by_body[owner[g.link][0]].append(g)

    for name, b in bodies.items():
        parent_el = world if b.parent is None else elements[b.parent]
        el = ET.SubElement(parent_el, "body", name=name, pos=_fmt(b.parent_H_body.p), quat=_fmt(b.parent_H_body.quat))
        elements[name] = el
        if b.parent is None:
            if options.floating_base:
                ET.SubElement(el, "freejoint", name="root")
        elif b.joint is not None:
            j = b.joint
            attrs = {"name": j.name, "type": "slide" if j.type == "prismatic" else "hinge", "axis": _fmt(j.axis)}
            if j.lower is not None and j.upper is not None:
                attrs["range"] = _fmt([j.lower, j.upper])
            if j.damping:
                attrs["damping"] = repr(j.damping)
            if j.friction:
                attrs["frictionloss"] = repr(j.friction)
            ET.SubElement(el, "joint", **attrs)
        m, c, inertia = combined_inertial(urdf, b)
        if m > 0.0:
            ET.SubElement(el, "inertial", pos=_fmt(c), mass=repr(m),
                          fullinertia=_fmt([inertia[0, 0], inertia[1, 1], inertia[2, 2],
                                            inertia[0, 1], inertia[0, 2], inertia[1, 2]]))
        for k, g in enumerate(geoms_by_body[name]):
            T = owner[g.link][1]
            attrs = {"name": g.name or f"{g.link}_{g.type}{k}", "type": g.type, "size": _fmt(g.size),
                     "friction": f"{g.friction} 0.005 0.0001"}
            if g.fromto is not None:
                a, bpt = T.apply(np.asarray(g.fromto[:3])), T.apply(np.asarray(g.fromto[3:]))
                attrs["fromto"] = _fmt(np.concatenate([a, bpt]))
            else:
                Tg = T @ Transform(_quat_matrix(g.quat), np.asarray(g.pos, float))
                attrs.update(pos=_fmt(Tg.p), quat=_fmt(Tg.quat))
            ET.SubElement(el, "geom", **attrs)
        for link, T in b.links:
            ET.SubElement(el, "site", name=link, pos=_fmt(T.p), quat=_fmt(T.quat))
            for sk in options.skins:
                if sk.link == link:
                    a, bpt = T.apply(np.asarray(sk.fromto[:3])), T.apply(np.asarray(sk.fromto[3:]))
                    ET.SubElement(el, "site", name=sk.name, type="capsule", size=_fmt(sk.size),
                                  fromto=_fmt(np.concatenate([a, bpt])))
            for sname, (slink, spos) in options.extra_sites.items():
                if slink == link:
                    Ts = T @ Transform(np.eye(3), np.asarray(spos, float))
                    ET.SubElement(el, "site", name=sname, pos=_fmt(Ts.p), quat=_fmt(Ts.quat))

    sensor = ET.SubElement(mj, "sensor")
    for s in urdf.ft_sensors:
        j = urdf.joints[s.joint]
        if s.frame == "child":
            child_H_sensor = Transform.identity()
        elif s.frame == "sensor":
            child_H_sensor = s.origin
        else:
            child_H_sensor = j.origin.inverse()
        ET.SubElement(elements[j.child], "site", name=f"ft/{s.name}", pos=_fmt(child_H_sensor.p),
                      quat=_fmt(child_H_sensor.quat))
        ET.SubElement(sensor, "force", name=f"{s.name}_force", site=f"ft/{s.name}")
        ET.SubElement(sensor, "torque", name=f"{s.name}_torque", site=f"ft/{s.name}")
        ET.SubElement(custom, "text", name=f"ft:{s.name}",
                      data=f"joint={s.joint} parent={owner[j.parent][0]} child={j.child} "
                           f"frame={s.frame} direction={s.measure_direction}")

    for sk in options.skins:
        ET.SubElement(sensor, "touch", name=sk.name, site=sk.name)
    act = ET.SubElement(mj, "actuator")
    for b in bodies.values():
        if b.joint is not None:
            attrs = {"name": b.joint.name, "joint": b.joint.name, "gear": "1"}
            effort = options.effort_limits.get(b.joint.name, b.joint.effort)
            if effort:
                attrs["ctrlrange"] = _fmt([-effort, effort])
            ET.SubElement(act, "motor", **attrs)
    if not len(sensor):
        mj.remove(sensor)
    if not len(custom):
        mj.remove(custom)
    return mj


def _quat_matrix(q):
    from wbc_jax.spatial.numpy_frames import quat_to_matrix

    return quat_to_matrix(q)


def to_string(el: ET.Element) -> str:
    ET.indent(el)
    return ET.tostring(el, encoding="unicode")
