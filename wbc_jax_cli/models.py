"""``wbc-jax models list|build|inspect``: the described robots, their generated MJX-ready MJCF
and their structure (:func:`inspect_robot`)."""

from __future__ import annotations

from pathlib import Path

from wbc_jax_cli.common import (EXIT_ENV, EXIT_OK, CliError, Parser, add_robot, check_robot, epilog, out_dir,
                                out_file, run_recorded)


def _models_list(args, argv):
    from wbc_jax.errors import ModelError
    from wbc_jax.robot.description import all_descriptions

    for d in all_descriptions():
        try:
            names = d.robot_names()
        except ModelError as e:
            raise CliError(str(e), EXIT_ENV) from None
        for n in names:
            print(n)
    return EXIT_OK


def _models_build(args, argv):
    from wbc_jax.robot.generate import SCENES

    robots = [check_robot(args.robot)]
    out = out_dir(args.out)

    def job():
        from wbc_jax.robot.generate import generate

        written = []
        scenes = SCENES if args.scene == "all" else (args.scene,)
        for r in robots:
            for sc in scenes:
                xml = generate(r, scene=sc, locked_joints=args.lock or None)
                stem = Path(r).stem
                path = out / f"{stem}{'' if sc == 'none' else '_' + sc}.xml"
                path.write_text(xml)
                written.append(path.name)
                print(f"wrote {path}")
        return EXIT_OK, {"written": written}

    return run_recorded(out, argv, args, job)


def inspect_robot(robot) -> dict:
    """Joints, frames, F/T sensors, F/T sub-trees and mass of a loaded robot (a JSON-able dict)."""
    import mujoco
    import numpy as np

    from wbc_jax.dynamics import total_mass
    from wbc_jax.estimation.subtrees import subtree_partition

    m = robot.mj_model
    joints = []
    for name in robot.joint_names:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        joints.append({"name": name, "limits_rad": m.jnt_range[j].tolist() if m.jnt_limited[j] else None,
                       "damping": float(m.dof_damping[m.jnt_dofadr[j]])})
    part = subtree_partition(robot)
    body = lambda b: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b))  # noqa: E731
    subtrees = []
    for k, name in enumerate(part.names):
        members = part.members(k)
        subtrees.append({"root": name, "bodies": [body(b) for b in members],
                         "mass_kg": float(np.sum(m.body_mass[members]))})
    return {"name": robot.name, "floating_base": bool(robot.floating_base), "nv": int(robot.nv),
            "n_joints": int(robot.n_joints), "mass_kg": float(np.asarray(total_mass(robot))),
            "joints": joints, "bodies": list(robot.body_names), "frames": list(robot.frame_names),
            "ft_sensors": [{"name": s.name, "frame": s.frame, "parent_body": s.parent_body,
                            "child_body": s.child_body, "measure_direction": s.measure_direction}
                           for s in robot.ft_sensors],
            "subtrees": subtrees}


def _models_inspect(args, argv):
    import json

    check_robot(args.robot)
    if args.out:
        out_file(args.out)
    import wbc_jax

    robot = wbc_jax.load_robot(args.robot)
    info = inspect_robot(robot)
    if args.out:
        Path(args.out).write_text(json.dumps(info, indent=2) + "\n")
    print(f"robot {info['name']}: {info['n_joints']} joints, nv = {info['nv']}, mass {info['mass_kg']:.4f} kg, "
          f"{len(info['bodies'])} bodies, {len(info['frames'])} frames")
    print("joints: " + ", ".join(j["name"] for j in info["joints"]))
    print("F/T sensors: " + ", ".join(f"{s['name']} ({s['parent_body']} | {s['child_body']})"
                                      for s in info["ft_sensors"]))
    print(f"sub-trees at the F/T sensors ({len(info['subtrees'])}):")
    for s in info["subtrees"]:
        print(f"  {s['root']}: {len(s['bodies'])} bodies, {s['mass_kg']:.3f} kg")
    print("frames: " + ", ".join(info["frames"]))
    if args.out:
        print(f"wrote {args.out}")
    return EXIT_OK


def register(sub):
    """Add ``models`` and its actions to the subcommands ``sub`` of ``wbc-jax``."""
    pm = sub.add_parser("models", help="list, build and inspect robot models",
                        description="Robot models: the described robots, their generated MJCF, their structure.")
    ms = pm.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser)
    p = ms.add_parser("list", help="list the described robots",
                      description="List the robots of the robot descriptions (models/*.toml).",
                      epilog=epilog("wbc-jax models list"))
    p.set_defaults(func=_models_list)
    p = ms.add_parser("build", help="write the generated MJX-ready MJCF of a robot",
                      description="Generate the MJX-ready MJCF of a robot (free base, F/T sensors as MuJoCo "
                                  "sensors, collision geometry, a scene) and write it as a self-contained file.",
                      epilog=epilog("wbc-jax models build --robot iCubGazeboV2_5 --scene table --out models/build",
                                    "Writes OUT/<robot>_<scene>.xml (loadable without icub-models: "
                                    "--robot OUT/<robot>_<scene>.xml) and OUT/run.json."))
    add_robot(p)
    p.add_argument("--scene", choices=("flat", "table", "none", "all"), default="flat",
                   help="scene of the model: flat ground, ground and a table in front (four-contacts), no "
                        "scene (the robot alone, no _<scene> suffix), or all three files (default flat)")
    p.add_argument("--lock", nargs="*", default=None, help="joints or groups (neck, wrists, torso) locked at 0")
    p.add_argument("--out", default="models/build", help="output folder (default models/build)")
    p.set_defaults(func=_models_build)
    p = ms.add_parser("inspect", help="joints, frames, F/T sensors, sub-trees and mass of a robot",
                      description="Print the joints, frames, F/T sensors, the sub-trees the F/T sensors cut the "
                                  "body tree into, and the mass of a robot; optionally as JSON.",
                      epilog=epilog("wbc-jax models inspect --robot iCubGazeboV2_5 --out "
                                    "results/models/iCubGazeboV2_5.json"))
    add_robot(p, required=True)
    p.add_argument("--out", default=None, help="also write the description as JSON to this file")
    p.set_defaults(func=_models_inspect)
