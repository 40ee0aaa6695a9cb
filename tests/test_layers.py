"""The library speaks of no robot and prints no noise: robot names come from descriptions only."""

import ast
import subprocess
import sys
from pathlib import Path

from wbc_jax.robot.description import read_description

ROOT = Path(__file__).resolve().parents[1]


def _docstring_nodes(tree):
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def _robot_names(desc) -> set:
    names = {c.name for c in desc.contacts} | {c.frame for c in desc.contacts}
    names |= {c.link for c in desc.contacts if c.link} | {g for c in desc.contacts for g in c.geom_names}
    names |= set(desc.capsule_links) | set(desc.home) | {j for js in desc.groups.values() for j in js}
    names |= set(desc.match_joints) | set(desc.match_links) | {s.name for s in desc.ft_sensors}
    names |= {s.joint for s in desc.ft_sensors}
    return names


def test_no_robot_names_in_the_library():
    """No string constant of wbc_jax/ (docstrings aside) is a frame, link, joint, geom or sensor
    name of a described robot: those come in through the robot's description."""
    names = set()
    for p in sorted((ROOT / "models").glob("*.toml")):
        names |= _robot_names(read_description(p))
    assert "l_sole" in names and "torso_pitch" in names  # the iCub's description is read
    hits = []
    for path in sorted((ROOT / "wbc_jax").rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        docs = _docstring_nodes(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
                words = set(node.value.replace(",", " ").replace("(", " ").replace(")", " ").split())
                for w in sorted(words & names):
                    hits.append(f"{path.relative_to(ROOT)}:{node.lineno}: {w!r}")
    assert not hits, "robot names in the library (put them in the robot's description):\n" + "\n".join(hits)


def test_no_warp_noise_where_warp_is_missing():
    """Importing the toolkit where MuJoCo Warp is not installed prints nothing (MJX's own
    'Failed to import warp' lines are dropped), and a program's own output still shows."""
    code = ("import sys; sys.modules['warp'] = None\n"
            "import wbc_jax, wbc_jax_cli\nfrom mujoco import mjx\nprint('own output')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "own output\n", r.stdout
