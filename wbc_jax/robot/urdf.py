"""A small, strict URDF reader.

Only what the model generator needs is read: links with their inertial and collision
elements, joints (type, frames, axis, limits, dynamics) and the top-level
``<sensor type="force_torque">`` elements. Everything else is ignored. Errors name the file
and the offending element (:class:`wbc_jax.errors.ModelError`).
"""

from __future__ import annotations

import dataclasses
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from wbc_jax.errors import ModelError
from wbc_jax.spatial.numpy_frames import Transform, rpy_to_matrix

MOVABLE_JOINT_TYPES = ("revolute", "continuous", "prismatic")
SUPPORTED_JOINT_TYPES = MOVABLE_JOINT_TYPES + ("fixed",)


@dataclasses.dataclass(frozen=True)
class Inertial:
    mass: float
    origin: Transform  # pose of the inertial frame (at the CoM) in the link frame
    inertia: np.ndarray  # (3, 3) about the CoM, inertial-frame axes


@dataclasses.dataclass(frozen=True)
class Collision:
    origin: Transform
    kind: str  # "mesh", "box", "cylinder", "sphere"
    size: tuple[float, ...] = ()
    mesh_file: str | None = None
    mesh_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclasses.dataclass
class Link:
    name: str
    inertial: Inertial | None
    collisions: list[Collision]
    visuals: list[Collision]


@dataclasses.dataclass(frozen=True)
class Joint:
    name: str
    type: str
    parent: str
    child: str
    origin: Transform  # pose of the child link frame in the parent link frame (at q = 0)
    axis: np.ndarray  # (3,) unit axis in the child link frame
    lower: float | None = None
    upper: float | None = None
    effort: float | None = None
    velocity: float | None = None
    damping: float = 0.0
    friction: float = 0.0


@dataclasses.dataclass(frozen=True)
class FTSensorSpec:
    """A URDF ``<sensor type="force_torque">`` element, as written in the file."""

    name: str
    joint: str
    frame: str  # "sensor", "child" or "parent"
    measure_direction: str  # "child_to_parent" or "parent_to_child"
    origin: Transform  # the sensor pose in the child link frame


@dataclasses.dataclass
class UrdfRobot:
    name: str
    path: Path
    links: dict[str, Link]
    joints: dict[str, Joint]
    ft_sensors: list[FTSensorSpec]

    @property
    def root(self) -> str:
        children = {j.child for j in self.joints.values()}
        roots = [n for n in self.links if n not in children]
        if len(roots) != 1:
            raise ModelError(f"{self.path}: expected exactly one root link, found {roots}")
        return roots[0]

    def child_joints(self, link: str) -> list[Joint]:
        return [j for j in self.joints.values() if j.parent == link]

    def resolve_mesh(self, filename: str, package_dirs: dict[str, Path] | None = None) -> Path:
        """Resolve ``package://pkg/...``, ``file://...`` or relative mesh paths."""
        if filename.startswith("package://"):
            pkg, _, rel = filename[len("package://"):].partition("/")
            candidates = []
            if package_dirs and pkg in package_dirs:
                candidates.append(Path(package_dirs[pkg]) / rel)
            for d in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
                if d:
                    candidates.append(Path(d) / pkg / rel)
            # The usual install layout: <share>/<pkg>/robots/<name>/model.urdf.
            for parent in self.path.parents:
                if parent.name == pkg:
                    candidates.append(parent / rel)
                candidates.append(parent / pkg / rel)
            for c in candidates:
                if c.is_file():
                    return c
            raise ModelError(f"{self.path}: cannot resolve mesh {filename!r} (tried {len(candidates)} places)")
        if filename.startswith("file://"):
            filename = filename[len("file://"):]
        p = Path(filename)
        if not p.is_absolute():
            p = self.path.parent / p
        if not p.is_file():
            raise ModelError(f"{self.path}: mesh file {filename!r} not found")
        return p


def _floats(text: str | None, n: int, what: str, default=None) -> np.ndarray:
    if text is None:
        if default is None:
            raise ModelError(f"missing {what}")
        return np.asarray(default, dtype=float)
    try:
        vals = np.array([float(t) for t in text.split()], dtype=float)
    except ValueError as e:
        raise ModelError(f"malformed {what}: {text!r}") from e
    if vals.shape != (n,) or not np.all(np.isfinite(vals)):
        raise ModelError(f"malformed {what}: expected {n} finite numbers, got {text!r}")
    return vals


def _origin(el: ET.Element | None, what: str) -> Transform:
    if el is None:
        return Transform.identity()
    xyz = _floats(el.get("xyz"), 3, f"{what} origin xyz", default=(0, 0, 0))
    rpy = _floats(el.get("rpy"), 3, f"{what} origin rpy", default=(0, 0, 0))
    return Transform(rpy_to_matrix(rpy), xyz)


def _geometry(el: ET.Element, origin: Transform, what: str) -> Collision | None:
    geom = el.find("geometry")
    if geom is None or len(geom) == 0:
        return None
    g = geom[0]
    if g.tag == "mesh":
        scale = tuple(_floats(g.get("scale"), 3, f"{what} mesh scale", default=(1, 1, 1)))
        return Collision(origin, "mesh", mesh_file=g.get("filename"), mesh_scale=scale)
    if g.tag == "box":
        return Collision(origin, "box", tuple(_floats(g.get("size"), 3, f"{what} box size")))
    if g.tag == "cylinder":
        return Collision(origin, "cylinder", (float(g.get("radius")), float(g.get("length"))))
    if g.tag == "sphere":
        return Collision(origin, "sphere", (float(g.get("radius")),))
    return None


def parse_urdf(path: str | os.PathLike) -> UrdfRobot:
    """Parse a URDF file; raise :class:`ModelError` naming the problem if it is not valid."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"URDF file not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ModelError(f"{path}: malformed XML: {e}") from e
    if root.tag != "robot":
        raise ModelError(f"{path}: root element is <{root.tag}>, expected <robot>")

    links: dict[str, Link] = {}
    for el in root.findall("link"):
        name = el.get("name")
        if not name:
            raise ModelError(f"{path}: <link> without a name")
        if name in links:
            raise ModelError(f"{path}: duplicate link {name!r}")
        inertial = None
        iel = el.find("inertial")
        if iel is not None:
            try:
                mass = float(iel.find("mass").get("value"))
                ie = iel.find("inertia")
                ixx, ixy, ixz, iyy, iyz, izz = (float(ie.get(k)) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"))
            except (AttributeError, TypeError, ValueError) as e:
                raise ModelError(f"{path}: link {name!r} has a malformed <inertial>") from e
            if not mass >= 0.0:
                raise ModelError(f"{path}: link {name!r} has negative mass {mass}")
            inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
            inertial = Inertial(mass, _origin(iel.find("origin"), f"link {name!r} inertial"), inertia)
        collisions = [c for c in (_geometry(c, _origin(c.find("origin"), name), name) for c in el.findall("collision")) if c]
        visuals = [c for c in (_geometry(c, _origin(c.find("origin"), name), name) for c in el.findall("visual")) if c]
        links[name] = Link(name, inertial, collisions, visuals)

    joints: dict[str, Joint] = {}
    for el in root.findall("joint"):
        name, jtype = el.get("name"), el.get("type")
        what = f"joint {name!r}"
        if not name:
            raise ModelError(f"{path}: <joint> without a name")
        if jtype not in SUPPORTED_JOINT_TYPES:
            raise ModelError(f"{path}: {what} has unsupported type {jtype!r} (supported: {SUPPORTED_JOINT_TYPES})")
        try:
            parent, child = el.find("parent").get("link"), el.find("child").get("link")
        except AttributeError as e:
            raise ModelError(f"{path}: {what} lacks <parent> or <child>") from e
        for ln in (parent, child):
            if ln not in links:
                raise ModelError(f"{path}: {what} refers to unknown link {ln!r}")
        axis = _floats(el.find("axis").get("xyz") if el.find("axis") is not None else None, 3, f"{what} axis",
                       default=(1, 0, 0))
        if jtype in MOVABLE_JOINT_TYPES:
            n = np.linalg.norm(axis)
            if n < 1e-9:
                raise ModelError(f"{path}: {what} has a zero axis")
            axis = axis / n
        lim = el.find("limit")
        dyn = el.find("dynamics")

        def _opt(e, k):
            return None if e is None or e.get(k) is None else float(e.get(k))

        lower, upper = _opt(lim, "lower"), _opt(lim, "upper")
        if jtype in ("revolute", "prismatic") and (lower is None or upper is None):
            raise ModelError(f"{path}: {what} of type {jtype} needs <limit lower upper>")
        joints[name] = Joint(
            name, jtype, parent, child, _origin(el.find("origin"), what), axis,
            lower if jtype != "continuous" else None, upper if jtype != "continuous" else None,
            _opt(lim, "effort"), _opt(lim, "velocity"), _opt(dyn, "damping") or 0.0, _opt(dyn, "friction") or 0.0,
        )
    children = [j.child for j in joints.values()]
    dup = {c for c in children if children.count(c) > 1}
    if dup:
        raise ModelError(f"{path}: links with several parent joints: {sorted(dup)}")

    ft: list[FTSensorSpec] = []
    for el in root.findall("sensor"):  # top-level elements only, not those inside <gazebo>
        if el.get("type") != "force_torque":
            continue
        name = el.get("name")
        pj = el.find("parent")
        if pj is None or pj.get("joint") not in joints:
            raise ModelError(f"{path}: force_torque sensor {name!r} must name an existing <parent joint>")
        ftel = el.find("force_torque")
        frame = (ftel.findtext("frame") if ftel is not None else None) or "child"
        direction = (ftel.findtext("measure_direction") if ftel is not None else None) or "child_to_parent"
        frame, direction = frame.strip(), direction.strip()
        if frame not in ("sensor", "child", "parent"):
            raise ModelError(f"{path}: sensor {name!r} has unknown <frame> {frame!r}")
        if direction not in ("child_to_parent", "parent_to_child"):
            raise ModelError(f"{path}: sensor {name!r} has unknown <measure_direction> {direction!r}")
        ft.append(FTSensorSpec(name, pj.get("joint"), frame, direction, _origin(el.find("origin"), f"sensor {name!r}")))

    robot = UrdfRobot(root.get("name", path.stem), path, links, joints, ft)
    _ = robot.root  # validates a single tree root
    return robot


def read_stl(path: Path) -> np.ndarray:
    """Vertices (k, 3) of a binary or ASCII STL file."""
    data = Path(path).read_bytes()
    if data[:5] == b"solid" and b"facet" in data[:512]:
        verts = [list(map(float, line.split()[1:4])) for line in data.decode(errors="replace").splitlines()
                 if line.strip().startswith("vertex")]
        return np.asarray(verts, dtype=float).reshape(-1, 3)
    n = int(np.frombuffer(data[80:84], np.uint32)[0])
    rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    if len(data) < 84 + n * rec.itemsize:
        raise ModelError(f"truncated STL file {path}")
    tri = np.frombuffer(data[84:84 + n * rec.itemsize], dtype=rec)
    return tri["v"].reshape(-1, 3).astype(float)
