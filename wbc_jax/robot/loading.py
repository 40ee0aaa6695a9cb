"""``load_robot``: a described robot's name, a URDF or an MJCF file -> :class:`Robot`."""

from __future__ import annotations

import os
from pathlib import Path

import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from wbc_jax.errors import ModelError
from wbc_jax.robot.description import description_for_urdf
from wbc_jax.robot.generate import DEFAULT_ROBOT, generate, resolve
from wbc_jax.robot.parameter_file import load_inertial_parameters
from wbc_jax.robot.robot import ContactInfo, FTSensor, Robot, RobotInfo, inertial_parameters_from_mujoco
from wbc_jax.robot.urdf import parse_urdf


def load_robot(name_or_path: str | os.PathLike = DEFAULT_ROBOT, *, floating_base: bool = True,
               locked_joints=None, scene: str = "flat", parameters: str | os.PathLike | None = None) -> Robot:
    """Load a robot.

    Args:
      name_or_path: a robot name served by a robot description (default
        ``"iCubGazeboV2_5"``; :mod:`wbc_jax.robot.description`), a ``.urdf`` path (converted
        by :func:`wbc_jax.robot.generate.generate`, with the description it matches) or an
        MJCF ``.xml`` path (loaded as is; F/T sensors are recovered from the ``ft:<name>``
        custom text fields the generator writes).
      floating_base: URDF only: add a free joint on the root link.
      locked_joints: URDF only: ``{joint_or_group: angle}`` or names to lock at 0.
      scene: URDF only: ``"none"``, ``"flat"`` (ground) or ``"table"``.
      parameters: an inertial-parameter file (:mod:`wbc_jax.robot.parameter_file`, e.g. from
        ``wbc-jax identify inertial``): the robot's ``inertial_params`` (used by every
        dynamics, estimation and control function) are those of the file. A file for another
        robot, or whose bodies differ from the model's, or with physically inconsistent bodies,
        is refused. ``robot.mj_model`` keeps the model's own values (write the parameters into
        a simulator model with :func:`wbc_jax.robot.mujoco_inertials_from_parameters`).
    """
    p = Path(name_or_path)
    if p.suffix.lower() in (".xml", ".mjcf"):
        if locked_joints:
            raise ModelError("locked_joints applies to URDF sources; the MJCF is loaded as written")
        if not p.is_file():
            raise ModelError(f"MJCF file not found: {p}")
        try:
            m = mujoco.MjModel.from_xml_path(str(p))
        except ValueError as e:
            raise ModelError(f"{p}: MuJoCo cannot load it: {e}") from e
        robot = robot_from_mujoco(m, name=p.stem, source=str(p))
    else:
        xml = generate(name_or_path, floating_base=floating_base, locked_joints=locked_joints, scene=scene)
        m = mujoco.MjModel.from_xml_string(xml)
        robot = robot_from_mujoco(m, name=m.names[:m.names.index(b"\0")].decode() or str(name_or_path),
                                  source=str(name_or_path))
    if parameters is None:
        return robot
    pi = load_inertial_parameters(parameters, robot)
    return robot.with_inertial_parameters(jnp.asarray(pi, dtype=robot.inertial_params.dtype))


def controller_defaults(name_or_path: str | os.PathLike = DEFAULT_ROBOT) -> dict:
    """``{gain: value}``: the controller defaults of a robot's description (its ``[controller]``
    table, :attr:`Robot.controller_defaults`) without building the robot: read from the
    description of a robot name or URDF, or from a generated MJCF's ``controller:defaults``
    field. Empty for a robot without them."""
    path, desc = resolve(name_or_path)
    if path.suffix.lower() == ".urdf":
        desc = desc or description_for_urdf(parse_urdf(path))
        return dict(desc.controller) if desc else {}
    try:
        m = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as e:
        raise ModelError(f"{path}: MuJoCo cannot load it: {e}") from None
    return dict(_description(m)["controller"])


def _text_fields(m: mujoco.MjModel):
    """``[(name, {key: value})]`` of the model's custom text fields (``key=value`` words)."""
    out = []
    for t in range(m.ntext):
        tname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_TEXT, t) or ""
        adr = m.text_adr[t]
        data = m.text_data[adr:adr + m.text_size[t]].decode().rstrip("\0")
        out.append((tname, dict(kv.split("=", 1) for kv in data.split() if "=" in kv)))
    return out


def description_fields(m: mujoco.MjModel) -> tuple[tuple, tuple]:
    """``(contacts, joint_groups)`` of a generated model: the :class:`ContactInfo` of its
    ``contact:<name>`` text fields and the ``(group, joints)`` of its ``group:<name>`` ones,
    in the model's order (empty for a model without a robot description)."""
    d = _description(m)
    return d["contacts"], d["groups"]


def _description(m: mujoco.MjModel) -> dict:
    contacts, groups, couplings, motors = [], [], [], []
    controller, crouch = (), ()
    for tname, fields in _text_fields(m):
        listed = lambda k: tuple(x for x in fields.get(k, "").split(",") if x)  # noqa: E731
        if tname.startswith("contact:"):
            contacts.append(ContactInfo(tname[8:], fields["kind"], fields["frame"], listed("geoms"), listed("joints")))
        elif tname.startswith("group:"):
            groups.append((tname[6:], listed("joints")))
        elif tname.startswith("coupling:"):
            params = {k: float(v) for k, v in fields.items() if k not in ("mechanism", "joints", "motors")}
            couplings.append((tname[9:], fields["mechanism"], listed("joints"), listed("motors"),
                              tuple(sorted(params.items()))))
        elif tname == "controller:defaults":
            controller = tuple(sorted((k, float(v)) for k, v in fields.items()))
        elif tname == "crouch:legs":
            crouch = tuple((k, float(v)) for k, v in fields.items())
        elif tname.startswith("motor:"):
            motors.append((int(tname[6:]), (fields["pattern"], float(fields["stall"]), float(fields["viscous"]),
                                            float(fields["coulomb"]))))
    return dict(contacts=tuple(contacts), groups=tuple(groups), couplings=tuple(couplings),
                motors=tuple(row for _, row in sorted(motors)), controller=controller, crouch=crouch)


def robot_from_mujoco(m: mujoco.MjModel, name: str = "robot", source: str = "") -> Robot:
    """Build a :class:`Robot` from a compiled ``mujoco.MjModel``."""
    J = mujoco.mjtJoint
    floating = False
    joint_names = []
    for j in range(m.njnt):
        t = int(m.jnt_type[j])
        if t == int(J.mjJNT_FREE):
            if m.jnt_bodyid[j] != 1 or j != 0:
                raise ModelError(f"{name}: a free joint is supported only on the root body (joint {j})")
            floating = True
        elif t in (int(J.mjJNT_HINGE), int(J.mjJNT_SLIDE)):
            joint_names.append(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}")
        else:
            raise ModelError(f"{name}: joint {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)!r} is a ball "
                             "joint; only hinge, slide and a root free joint are supported")
    roots = {int(m.body_rootid[b]) for b in range(1, m.nbody)}
    if len(roots) != 1:
        raise ModelError(f"{name}: expected one kinematic tree, found {len(roots)} root bodies")
    body_names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in range(1, m.nbody))

    # Frames: every site, then every body not already named by a site.
    names, fbody, fpos, frot = [], [], [], []
    for s in range(m.nsite):
        names.append(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, s) or f"site{s}")
        fbody.append(m.site_bodyid[s])
        fpos.append(m.site_pos[s])
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.site_quat[s])
        frot.append(R.reshape(3, 3))
    taken = set(names)
    for b in range(1, m.nbody):
        if body_names[b - 1] not in taken:
            names.append(body_names[b - 1])
            fbody.append(b)
            fpos.append(np.zeros(3))
            frot.append(np.eye(3))

    # F/T sensors, contacts and joint groups from the generator's custom text fields.
    ft = []
    for tname, fields in _text_fields(m):
        if not tname.startswith("ft:"):
            continue
        sname = tname[3:]
        ids = []
        for suffix in ("force", "torque"):
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, f"{sname}_{suffix}")
            if sid < 0:
                raise ModelError(f"{name}: F/T sensor {sname!r} lacks the MuJoCo sensor {sname}_{suffix}")
            ids.append(int(m.sensor_adr[sid]))
        ft.append(FTSensor(sname, f"ft/{sname}", fields["parent"], fields["child"], fields["joint"],
                           fields["frame"], fields["direction"], ids[0], ids[1]))
    described = _description(m)

    nv = m.nv
    anc = np.zeros((m.nbody, nv))
    for b in range(1, m.nbody):
        x = b
        while x > 0:
            for k in range(m.body_dofadr[x], m.body_dofadr[x] + m.body_dofnum[x]):
                anc[b, k] = 1.0
            x = m.body_parentid[x]

    desc = np.zeros((m.nbody, m.nbody))
    for i in range(1, m.nbody):
        x = i
        while x > 0:
            desc[x, i] = 1.0
            x = m.body_parentid[x]
    info = RobotInfo(
        name=name, source=source, mj_model=m, floating_base=floating, joint_names=tuple(joint_names),
        body_names=body_names, frame_names=tuple(names), frame_body=np.asarray(fbody, dtype=np.int32),
        frame_pos=np.asarray(fpos, dtype=float).reshape(-1, 3), frame_rot=np.asarray(frot, dtype=float).reshape(-1, 3, 3),
        ft_sensors=tuple(ft), dof_ancestors=anc, root_body=1, descendants=desc,
        contacts=described["contacts"], joint_groups=described["groups"], couplings=described["couplings"],
        motor_table=described["motors"], controller_defaults=described["controller"], crouch=described["crouch"],
    )
    mx = mjx.put_model(m, impl="jax")
    return Robot.create(mx, jnp.asarray(inertial_parameters_from_mujoco(m)), info)
