"""Model generation: a robot's URDF and its description in, MJX-ready MJCF text out.

:func:`generate` reads the URDF (:mod:`wbc_jax.robot.urdf`), takes from the robot's
description (:mod:`wbc_jax.robot.description`) what the URDF does not say, and writes the MJCF
with :mod:`wbc_jax.robot.mjcf`:

* **soles**: one thin box per foot contact, in the axes of the contact's frame. With
  ``geometry = "mesh"`` the box's bottom face is the bottom of the foot mesh and its footprint
  the bounding rectangle of the mesh vertices within 3 mm of that bottom (where the link has
  no mesh file, its URDF box collision is used); otherwise the description's rectangle and
  offset. A site ``<contact name>`` sits on the bottom face, below the frame origin, with the
  frame's axes: that is the frame of the contact surface;
* **capsules**: one per ``[capsules] links`` entry, along the longest axis of the link mesh's
  bounding box, radius half the larger of the two other extents (skipped for a link without
  a mesh file);
* **skin**: with ``[capsules] skin_margin``, a touch sensor ``<link>_skin`` on a capsule that
  much larger than each capsule (the simulated contact flags of a tactile skin);
* **F/T sensors** of the description's ``[[ft_sensors]]``, besides the URDF's own;
* **torque limits** of ``[torque_limits]`` replace the URDF effort of those joints;
* the robot stands on the ground (lowest sole point at ``z = 0``) in its ``[home]`` posture,
  which is also the ``home`` keyframe.

A URDF without a description gets no collision geometry (a fixed-base arm or a model for
dynamics only); it can still be simulated floating in the ``none`` scene.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

from wbc_jax.errors import ModelError, UnknownNameError
from wbc_jax.robot.description import (RobotDescription, check_against_urdf, description_for_urdf, expand_groups,
                                       find_description)
from wbc_jax.robot.mjcf import ENV_COLLISION, GeomSpec, MjcfOptions, build_mjcf, to_string
from wbc_jax.robot.urdf import FTSensorSpec, UrdfRobot, parse_urdf, read_stl
from wbc_jax.spatial.numpy_frames import Transform, rpy_to_matrix

SCENES = ("none", "flat", "table")
#: The robot loaded when none is named.
DEFAULT_ROBOT = "iCubGazeboV2_5"
#: Height above the bottom of a foot mesh within which vertices count as the sole (m).
SOLE_BAND = 0.003


def resolve(name_or_path, description: RobotDescription | None = None) -> tuple[Path, RobotDescription | None]:
    """A robot name or a URDF/MJCF path -> (file path, its description or None)."""
    p = Path(name_or_path)
    if p.suffix.lower() in (".urdf", ".xml", ".mjcf") or p.exists():
        if not p.is_file():
            raise ModelError(f"robot model file not found: {p}")
        return p, description
    desc = description or find_description(str(name_or_path))
    if desc.listing is not None and str(name_or_path) not in desc.robot_names():
        raise UnknownNameError(f"{desc.name} robot", str(name_or_path), desc.robot_names())
    path = desc.urdf_path(str(name_or_path))
    if not path.is_file():
        raise ModelError(f"robot {name_or_path!r}: its URDF {path} does not exist")
    return path, desc


def generate(name_or_path=DEFAULT_ROBOT, *, floating_base: bool = True, locked_joints=None, scene: str = "flat",
             description: RobotDescription | None = None, geoms=None) -> str:
    """MJCF text of a robot (and scene) generated from its URDF and description.

    Args:
      name_or_path: a robot name served by a description (``"iCubGazeboV2_5"``, see
        :func:`wbc_jax.robot.description.find_description`) or a ``.urdf`` path (its
        description is the one whose ``[match]`` it satisfies, if any).
      floating_base: give the root link a free joint.
      locked_joints: ``{joint_or_group: value}`` or a list of names (locked at 0); the
        description's ``[groups]`` names are expanded.
      scene: ``"none"`` (robot only), ``"flat"`` (ground plane) or ``"table"`` (ground plus a
        table in front of the robot under its ``[scenes.table] support`` capsules in the home
        posture).
      description: use this description instead of looking one up.
      geoms: collision primitives instead of the description's (sole contact sites are still
        added for mesh-fitted feet only when ``geoms`` is None).
    """
    if scene not in SCENES:
        raise ModelError(f"unknown scene {scene!r}; choose one of {SCENES}")
    path, desc = resolve(name_or_path, description)
    if path.suffix.lower() != ".urdf":
        raise ModelError(f"{path}: the generator reads URDF; load an MJCF directly with wbc_jax.load_robot")
    urdf = parse_urdf(path)
    if desc is None:
        desc = description_for_urdf(urdf)
    if desc is not None:
        check_against_urdf(desc, urdf)
        urdf = _with_description_sensors(urdf, desc)
    locked = expand_groups(desc.groups if desc else {}, locked_joints)
    sites, skins = {}, ()
    if geoms is None:
        geoms, sites = collision_geoms(urdf, desc) if desc else ((), {})
        skins = skin_volumes(geoms, desc) if desc else ()
    name = path.parent.name if path.name == "model.urdf" else path.stem
    opts = MjcfOptions(floating_base=floating_base, locked_joints=locked, geoms=tuple(geoms), extra_sites=sites,
                       skins=skins, effort_limits=dict(desc.torque_limits) if desc else {})
    root = build_mjcf(urdf, opts, model_name=name)
    if desc is not None:
        _write_description_fields(root, desc, locked)
    # Put the robot on the ground: lowest collision point at z = 0 in the zero (or home) posture.
    home = {k: v for k, v in desc.home.items() if k not in locked} if desc else {}
    m = _compile(root)
    qpos = _posture(m, home)
    height = _lowest_geom_point(m, qpos)
    body = root.find("worldbody/body")
    pos = np.array([float(x) for x in body.get("pos").split()])
    pos[2] -= height if np.isfinite(height) else 0.0
    body.set("pos", " ".join(repr(float(x)) for x in pos))
    if floating_base:
        m = _compile(root)
        qpos = _posture(m, home)
        key = ET.SubElement(root, "keyframe")
        ET.SubElement(key, "key", name="home", qpos=" ".join(repr(float(x)) for x in qpos))
    if scene != "none":
        _add_scene(root, scene, m if floating_base else _compile(root), qpos, desc)
    return to_string(root)


def _write_description_fields(root: ET.Element, desc: RobotDescription, locked: dict):
    """Custom text fields that carry the description into the MJCF, so that a generated file
    is self-contained: ``contact:<name>`` (kind, frame, geoms, joints of each contact),
    ``group:<name>`` (joint groups; locked joints left out), ``coupling:<name>`` (coupled
    transmissions), ``motor:<k>`` (the nominal motor table, in order), ``controller:defaults``
    (the controller's gains of the description) and ``crouch:legs`` (the crouch factors). Read back by
    :func:`wbc_jax.robot.loading.robot_from_mujoco`."""
    custom = root.find("custom")
    if custom is None:
        custom = ET.SubElement(root, "custom")
    groups = {g: [j for j in joints if j not in locked] for g, joints in desc.groups.items()}
    for c in desc.contacts:
        joints = ",".join(groups[c.joints]) if c.joints else ""
        ET.SubElement(custom, "text", name=f"contact:{c.name}",
                      data=f"kind={c.kind} frame={c.frame} geoms={','.join(c.geom_names)} joints={joints}")
    for g, joints in groups.items():
        ET.SubElement(custom, "text", name=f"group:{g}", data=f"joints={','.join(joints)}")
    for gname, mechanism, joints, motors, params in desc.couplings:
        extra = " ".join(f"{k}={v!r}" for k, v in params.items())
        ET.SubElement(custom, "text", name=f"coupling:{gname}",
                      data=f"mechanism={mechanism} joints={','.join(joints)} motors={','.join(motors)} {extra}".strip())
    for k, (pattern, stall, viscous, coulomb) in enumerate(desc.motors):
        ET.SubElement(custom, "text", name=f"motor:{k}",
                      data=f"pattern={pattern} stall={stall!r} viscous={viscous!r} coulomb={coulomb!r}")
    if desc.controller:
        ET.SubElement(custom, "text", name="controller:defaults",
                      data=" ".join(f"{k}={v!r}" for k, v in sorted(desc.controller.items())))
    crouch = {j: v for j, v in desc.crouch.items() if j not in locked}
    if crouch:
        ET.SubElement(custom, "text", name="crouch:legs", data=" ".join(f"{j}={v!r}" for j, v in crouch.items()))


def _with_description_sensors(urdf: UrdfRobot, desc: RobotDescription) -> UrdfRobot:
    """The URDF with the description's F/T sensors added (a name the URDF has is refused)."""
    if not desc.ft_sensors:
        return urdf
    have = {s.name for s in urdf.ft_sensors}
    extra = []
    for s in desc.ft_sensors:
        if s.name in have:
            raise ModelError(f"robot description {desc.name!r}: F/T sensor {s.name!r} is already in {urdf.path}")
        extra.append(FTSensorSpec(s.name, s.joint, s.frame, s.direction,
                                  Transform(rpy_to_matrix(np.asarray(s.rpy)), np.asarray(s.xyz, float))))
    return UrdfRobot(urdf.name, urdf.path, urdf.links, urdf.joints, list(urdf.ft_sensors) + extra)


def _mesh_vertices(urdf: UrdfRobot, link: str):
    """Vertices of a link's collision (or visual) meshes in the link frame, or None."""
    pts = []
    for c in urdf.links[link].collisions + urdf.links[link].visuals:
        if c.kind != "mesh" or not c.mesh_file or not c.mesh_file.lower().endswith(".stl"):
            continue
        try:
            path = urdf.resolve_mesh(c.mesh_file)
        except ModelError:
            continue
        v = read_stl(path) * np.asarray(c.mesh_scale)
        pts.append(c.origin.apply(v))
        break
    return np.concatenate(pts) if pts else None


def _link_H(urdf: UrdfRobot, parent: str, child: str) -> Transform:
    """Pose of a descendant link ``child`` in ``parent``, through fixed joints only."""
    chain = []
    link = child
    while link != parent:
        j = next((j for j in urdf.joints.values() if j.child == link), None)
        if j is None or j.type != "fixed":
            raise ModelError(f"{child!r} is not rigidly attached to {parent!r}")
        chain.append(j.origin)
        link = j.parent
    T = Transform.identity()
    for o in reversed(chain):
        T = T @ o
    return T


def _sole_from_mesh(urdf: UrdfRobot, foot: str, sole: str):
    """``(lo, hi, z0)``: the sole rectangle's corners and bottom height in the ``sole`` frame."""
    foot_H_sole = _link_H(urdf, foot, sole)
    v = _mesh_vertices(urdf, foot)
    if v is not None:
        vs = foot_H_sole.inverse().apply(v)
        z0 = vs[:, 2].min()
        if abs(z0) > 0.02:
            raise ModelError(f"{sole!r} is {z0:.4f} m from the bottom of the {foot} mesh; expected it on the sole")
        bottom = vs[vs[:, 2] < z0 + SOLE_BAND]
        return bottom[:, :2].min(0), bottom[:, :2].max(0), z0
    boxes = [c for c in urdf.links[foot].collisions if c.kind == "box"]
    if not boxes:
        raise ModelError(f"cannot size the {sole} box: no mesh and no box collision on {foot!r}")
    b = boxes[0]
    corners = np.array([[sx, sy, 0] for sx in (-.5, .5) for sy in (-.5, .5)]) * np.array([*b.size[:2], 0])
    cs = foot_H_sole.inverse().apply(b.origin.apply(corners))
    return cs[:, :2].min(0), cs[:, :2].max(0), cs[:, 2].min() - b.size[2] / 2


def collision_geoms(urdf: UrdfRobot, desc: RobotDescription) -> tuple[tuple[GeomSpec, ...], dict]:
    """Collision primitives and extra sites ``{name: (link, pos_in_link)}`` of a described robot."""
    geoms, sites = [], {}
    for c in desc.feet():
        if c.geometry == "mesh":
            lo, hi, z0 = _sole_from_mesh(urdf, c.link, c.frame)
        else:
            x0, x1, y0, y1 = c.rectangle
            lo, hi, z0 = np.array([x0, y0]), np.array([x1, y1]), c.offset
        half = (hi - lo) / 2
        centre = (hi + lo) / 2
        geoms.append(GeomSpec(c.frame, "box", (half[0], half[1], c.thickness / 2),
                              pos=(centre[0], centre[1], z0 + c.thickness / 2), name=c.box_name))
        sites[c.name] = (c.frame, (0.0, 0.0, float(z0)))
    for c in desc.hands():
        if c.name != c.frame:
            sites[c.name] = (c.frame, (0.0, 0.0, float(c.offset)))
    for link in desc.capsule_links:
        v = _mesh_vertices(urdf, link)
        if v is None:
            continue
        lo, hi = v.min(0), v.max(0)
        ext = hi - lo
        ax = int(np.argmax(ext))
        r = 0.5 * max(np.delete(ext, ax))
        c = (hi + lo) / 2
        a, b = c.copy(), c.copy()
        half_len = max(ext[ax] / 2 - r, 1e-3)
        a[ax] -= half_len
        b[ax] += half_len
        geoms.append(GeomSpec(link, "capsule", (r,), fromto=(*a, *b), name=f"{link}_capsule"))
    return tuple(geoms), sites


def skin_volumes(geoms, desc: RobotDescription) -> tuple[GeomSpec, ...]:
    """Touch-sensor volumes of the skin: the described capsules grown by ``skin_margin``."""
    if desc.skin_margin is None:
        return ()
    return tuple(GeomSpec(g.link, "capsule", (g.size[0] + desc.skin_margin,), fromto=g.fromto, name=f"{g.link}_skin")
                 for g in geoms if g.link in desc.capsule_links and g.type == "capsule")


def _compile(root: ET.Element) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    except ValueError as e:
        raise ModelError(f"generated MJCF does not compile: {e}") from e


def _posture(m: mujoco.MjModel, joints: dict) -> np.ndarray:
    qpos = m.qpos0.copy()
    for j, v in joints.items():
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        if jid >= 0:
            qpos[m.jnt_qposadr[jid]] = v
    return qpos


def _lowest_geom_point(m: mujoco.MjModel, qpos) -> float:
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    lowest = np.inf  # over the boxes (soles): arms and hands do not support the robot
    for g in range(m.ngeom):
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            R = d.geom_xmat[g].reshape(3, 3)
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * m.geom_size[g]
            lowest = min(lowest, (d.geom_xpos[g] + corners @ R.T)[:, 2].min())
    return lowest


def _add_scene(root: ET.Element, scene: str, m: mujoco.MjModel, qpos, desc: RobotDescription | None):
    asset = root.find("asset") or ET.SubElement(root, "asset")
    ET.SubElement(asset, "texture", name="grid", type="2d", builtin="checker", rgb1=".2 .3 .4", rgb2=".1 .2 .3",
                  width="512", height="512")
    ET.SubElement(asset, "material", name="grid", texture="grid", texrepeat="8 8", reflectance=".1")
    world = root.find("worldbody")
    ET.SubElement(world, "light", pos="0 0 3", dir="0 0 -1", directional="true")
    floor = ET.Element("geom", name="floor", type="plane", size="0 0 0.05", material="grid",
                       friction="1 0.005 0.0001", **ENV_COLLISION)
    world.insert(0, floor)
    if scene == "table":
        if desc is None or desc.table is None:
            raise ModelError("the table scene needs a robot description with [scenes.table] (the capsules that "
                             f"rest on the table); {'no description' if desc is None else repr(desc.name)} has none")
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        sole = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, desc.table.forward_frame)
        forward = d.site_xmat[sole].reshape(3, 3)[:, 0]
        forward[2] = 0.0
        forward /= np.linalg.norm(forward)
        lows, xs = [], []
        for support in desc.table.support:
            g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, support)
            if g < 0:
                raise ModelError(f"[scenes.table] support {support!r} is not a geom of the generated model")
            R = d.geom_xmat[g].reshape(3, 3)
            r, hl = m.geom_size[g][:2]
            ends = d.geom_xpos[g] + np.array([[0, 0, -hl], [0, 0, hl]]) @ R.T
            lows.append(ends[:, 2].min() - r)
            xs.append(ends @ forward)
        top = min(lows) - 0.005  # just below the forearms: contact is made by lowering them
        near = min(min(x) for x in xs) - 0.04  # the whole forearm is above the table
        # The table is its top plate only (legs far away): the feet stand under its near edge,
        # as in front of a real table, and never touch it.
        depth, width, thickness = 0.3, 0.8, 0.03
        centre = forward * (near + depth / 2) + np.array([0, 0, top - thickness / 2])
        yaw = np.arctan2(forward[1], forward[0])
        ET.SubElement(world, "geom", name="table", type="box", size=f"{depth / 2} {width / 2} {thickness / 2}",
                      pos=" ".join(repr(float(x)) for x in centre), euler=f"0 0 {yaw}", rgba=".6 .45 .3 1",
                      friction="1 0.005 0.0001", **ENV_COLLISION)
