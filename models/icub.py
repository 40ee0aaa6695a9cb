"""The iCub, generated from the official ``icub-models`` URDFs.

Collision primitives (all the MJX contact model sees):

* **soles**: one thin box per foot, axes of the ``l_sole``/``r_sole`` frame, whose bottom
  face is the bottom of the foot mesh and whose footprint is the bounding rectangle of the
  mesh vertices within 3 mm of that bottom. In ``iCubGazeboV2_5`` the mesh bottom lies
  10.5 mm *below* the URDF sole frame (the URDF's own foot box agrees with the mesh), so a
  site ``l_sole_contact``/``r_sole_contact`` is added on the bottom face, below the sole
  frame origin, with the sole frame's axes: that is the frame of the contact surface;
* **forearms and hands**: one capsule each, along the longest axis of the mesh's bounding
  box, radius half the larger of the two other extents;
* **forearm and hand skin**: touch sensors ``{l,r}_forearm_skin`` and ``{l,r}_hand_skin`` on
  capsules 5 mm larger than the forearm's and hand's, the simulated contact flags of the
  iCub's tactile skin.

Where a mesh cannot be found (a URDF copied without its meshes) the URDF's own box
collision of the foot, or a nominal capsule, is used and a warning is not needed: the
resulting sizes are written into the MJCF, so a generated model is self-contained.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from models.mjcf import GeomSpec
from models.urdf import UrdfRobot, read_stl
from wbc_jax.errors import ModelError, UnknownNameError
from wbc_jax.spatial.numpy_frames import Transform

DEFAULT_ROBOT = "iCubGazeboV2_5"
FT_JOINTS = ("l_leg_ft_sensor", "r_leg_ft_sensor", "l_foot_ft_sensor", "r_foot_ft_sensor",
             "l_arm_ft_sensor", "r_arm_ft_sensor")
SOLE_FRAMES = {"l_foot": "l_sole", "r_foot": "r_sole"}
CAPSULE_LINKS = ("l_forearm", "r_forearm", "l_hand", "r_hand")
SOLE_THICKNESS = 0.01
SKIN_MARGIN = 0.005
# Joint-group names accepted by ``locked_joints`` (e.g. ``locked_joints=("neck", "wrists")``).
JOINT_GROUPS = {
    "torso": ("torso_pitch", "torso_roll", "torso_yaw"),
    "neck": ("neck_pitch", "neck_roll", "neck_yaw"),
    "wrists": ("l_wrist_prosup", "l_wrist_pitch", "l_wrist_yaw", "r_wrist_prosup", "r_wrist_pitch", "r_wrist_yaw"),
}


def robot_names() -> list[str]:
    import icub_models

    return sorted(n for n in icub_models.get_robot_names() if n.startswith("iCub"))


def urdf_path(name: str) -> Path:
    import icub_models

    names = icub_models.get_robot_names()
    if name not in names:
        raise UnknownNameError("icub-models robot", name, sorted(names))
    return Path(icub_models.get_model_file(name))


def is_icub(urdf: UrdfRobot) -> bool:
    return all(j in urdf.joints for j in FT_JOINTS) and all(s in urdf.links for s in SOLE_FRAMES.values())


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


def collision_geoms(urdf: UrdfRobot) -> tuple[tuple[GeomSpec, ...], dict]:
    """Collision primitives and extra sites ``{name: (link, pos_in_link)}`` of an iCub."""
    geoms, sites = [], {}
    for foot, sole in SOLE_FRAMES.items():
        foot_H_sole = _link_H(urdf, foot, sole)
        v = _mesh_vertices(urdf, foot)
        if v is not None:
            vs = foot_H_sole.inverse().apply(v)
            z0 = vs[:, 2].min()
            if abs(z0) > 0.02:
                raise ModelError(f"{sole!r} is {z0:.4f} m from the bottom of the {foot} mesh; expected it on the sole")
            bottom = vs[vs[:, 2] < z0 + 0.003]
            lo, hi = bottom[:, :2].min(0), bottom[:, :2].max(0)
        else:
            boxes = [c for c in urdf.links[foot].collisions if c.kind == "box"]
            if not boxes:
                raise ModelError(f"cannot size the {sole} box: no mesh and no box collision on {foot!r}")
            b = boxes[0]
            corners = np.array([[sx, sy, 0] for sx in (-.5, .5) for sy in (-.5, .5)]) * np.array([*b.size[:2], 0])
            cs = foot_H_sole.inverse().apply(b.origin.apply(corners))
            lo, hi = cs[:, :2].min(0), cs[:, :2].max(0)
            z0 = cs[:, 2].min() - b.size[2] / 2
        half = (hi - lo) / 2
        centre = (hi + lo) / 2
        geoms.append(GeomSpec(sole, "box", (half[0], half[1], SOLE_THICKNESS / 2),
                              pos=(centre[0], centre[1], z0 + SOLE_THICKNESS / 2), name=f"{sole}_box"))
        sites[f"{sole}_contact"] = (sole, (0.0, 0.0, float(z0)))
    for link in CAPSULE_LINKS:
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


def skin_volumes(geoms) -> tuple[GeomSpec, ...]:
    """Touch-sensor volumes of the forearm and hand skin: their capsules grown by 5 mm."""
    return tuple(GeomSpec(g.link, "capsule", (g.size[0] + SKIN_MARGIN,), fromto=g.fromto, name=f"{g.link}_skin")
                 for g in geoms if g.link in CAPSULE_LINKS and g.type == "capsule")


def expand_locked(locked) -> dict:
    """``{"neck": 0.0, "l_elbow": 0.3}`` or ``("neck", "wrists")`` -> ``{joint: value}``."""
    if locked is None:
        return {}
    if not isinstance(locked, dict):
        locked = {k: 0.0 for k in locked}
    out = {}
    for k, v in locked.items():
        for j in JOINT_GROUPS.get(k, (k,)):
            out[j] = float(v)
    return out


def default_package_dirs() -> dict:
    env = os.environ.get("WBC_JAX_ICUB_SHARE")
    return {"iCub": Path(env)} if env else {}
