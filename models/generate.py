"""Entry point of model generation: name or path in, MJCF text out."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

from models import icub
from models.mjcf import ENV_COLLISION, MjcfOptions, build_mjcf, to_string
from models.urdf import parse_urdf
from wbc_jax.errors import ModelError

SCENES = ("none", "flat", "table")
# Home posture of the iCub (arms forward, elbows bent) used for the table scene and the
# "home" keyframe. Angles in radians.
ICUB_HOME = {
    "l_shoulder_pitch": -0.5, "r_shoulder_pitch": -0.5, "l_shoulder_roll": 0.3, "r_shoulder_roll": 0.3,
    "l_elbow": 0.9, "r_elbow": 0.9,
}


def resolve(name_or_path) -> Path:
    """An icub-models robot name or a URDF/MJCF path -> file path."""
    p = Path(name_or_path)
    if p.suffix.lower() in (".urdf", ".xml", ".mjcf") or p.exists():
        if not p.is_file():
            raise ModelError(f"robot description not found: {p}")
        return p
    return icub.urdf_path(str(name_or_path))


def generate(name_or_path=icub.DEFAULT_ROBOT, *, floating_base: bool = True, locked_joints=None,
             scene: str = "flat", geoms=None) -> str:
    """MJCF text of a robot (and scene) generated from its URDF.

    Args:
      name_or_path: an ``icub-models`` name (``"iCubGazeboV2_5"``) or a ``.urdf`` path.
      floating_base: give the root link a free joint.
      locked_joints: ``{joint_or_group: value}`` or a list of names (locked at 0); iCub group
        names ``"torso"``, ``"neck"``, ``"wrists"`` are expanded.
      scene: ``"none"`` (robot only), ``"flat"`` (ground plane) or ``"table"`` (ground plus a
        table in front of the robot at forearm height in the home posture).
      geoms: collision primitives; default: the iCub soles/forearms/hands when the URDF is an
        iCub, otherwise none.
    """
    if scene not in SCENES:
        raise ModelError(f"unknown scene {scene!r}; choose one of {SCENES}")
    path = resolve(name_or_path)
    if path.suffix.lower() != ".urdf":
        raise ModelError(f"{path}: the generator reads URDF; load an MJCF directly with wbc_jax.load_robot")
    urdf = parse_urdf(path)
    is_icub = icub.is_icub(urdf)
    locked = icub.expand_locked(locked_joints)
    sites = {}
    if geoms is None:
        geoms, sites = icub.collision_geoms(urdf) if is_icub else ((), {})
    name = path.parent.name if path.name == "model.urdf" else path.stem
    skins = icub.skin_volumes(geoms) if is_icub else ()
    opts = MjcfOptions(floating_base=floating_base, locked_joints=locked, geoms=tuple(geoms), extra_sites=sites,
                       skins=skins)
    root = build_mjcf(urdf, opts, model_name=name)
    # Put the robot on the ground: lowest collision point at z = 0 in the zero (or home) posture.
    home = {k: v for k, v in ICUB_HOME.items() if k not in locked} if is_icub else {}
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
        _add_scene(root, scene, m if floating_base else _compile(root), qpos, is_icub)
    return to_string(root)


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


def _add_scene(root: ET.Element, scene: str, m: mujoco.MjModel, qpos, is_icub: bool):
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
        if not is_icub:
            raise ModelError("the table scene is defined for the iCub (it needs forearm geometry)")
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        sole = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "l_sole")
        forward = d.site_xmat[sole].reshape(3, 3)[:, 0]
        forward[2] = 0.0
        forward /= np.linalg.norm(forward)
        lows, xs = [], []
        for side in ("l", "r"):
            g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{side}_forearm_capsule")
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
