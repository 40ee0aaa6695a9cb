"""Write generated MJCF models to files.

    python -m models.build [--robot iCubGazeboV2_5] [--scene flat|table|none] [--out models/build]
    python -m models.build --all      # every iCub in icub-models, every scene

A generated file is self-contained (primitive geometry only, no meshes): it can be carried
to a machine without ``icub-models`` and loaded with ``wbc_jax.load_robot(path)``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from models import SCENES, generate
from models.icub import DEFAULT_ROBOT, robot_names


def main(argv=None):
    ap = argparse.ArgumentParser(description="Generate MJX-ready MJCF models from URDF")
    ap.add_argument("--robot", default=DEFAULT_ROBOT, help="icub-models name or URDF path")
    ap.add_argument("--scene", default="flat", choices=SCENES)
    ap.add_argument("--lock", nargs="*", default=None, help="joints or groups (neck, wrists, torso) to lock at 0")
    ap.add_argument("--all", action="store_true", help="every iCub model and scene")
    ap.add_argument("--out", default="models/build")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(n, s) for n in robot_names() for s in SCENES] if a.all else [(a.robot, a.scene)]
    for robot, scene in jobs:
        xml = generate(robot, scene=scene, locked_joints=a.lock)
        stem = Path(robot).stem if robot.endswith(".urdf") else robot
        path = out / f"{stem}{'' if scene == 'none' else '_' + scene}.xml"
        path.write_text(xml)
        print(path)


if __name__ == "__main__":
    main()
