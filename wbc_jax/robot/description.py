"""Robot descriptions: what a robot's URDF does not say and the toolkit needs.

A description is a small TOML file (``models/<robot>.toml`` in the project, or any file
passed by path) read into a :class:`RobotDescription`. It names the robot's model file and
adds, as data:

* the **contacts**: feet (a sole rectangle in a contact frame, fitted to the foot mesh or
  given) and hands (a frame, a collision capsule);
* **collision capsules** fitted to link meshes, and **skin** touch volumes around them;
* **F/T sensors** the URDF lacks as ``<sensor type="force_torque">`` elements;
* **torque limits** where the URDF's effort is a placeholder, with their source;
* the **home posture** (inside the joints' ranges), the **crouch** (``[crouch]``: how much each
  leg joint moves per radian of a crouch from the home posture, the knee by -1 or 1 and the
  hip and ankle pitch so that the feet keep their orientation) and the **joint groups**
  (``locked_joints`` accepts group names);
* the **controller's defaults** for this robot (``[controller]``: ``posture_kp``, the posture
  task's stiffness in s^-2, instead of the library's 30);
* the **coupled transmissions** (``[[couplings]]``: joints driven through a differential, their
  motors and the mechanism's parameters) and the **nominal motor table** (``[[motors]]``);
* the **table scene**: which capsules rest on the table and which frame points forward.

The format is versioned by its ``format`` key (:data:`FORMAT`); an unknown key, a missing
entry or a name the URDF does not have is a :class:`~wbc_jax.errors.ModelError` naming it.

Where descriptions are found (:func:`find_description`): the directories of the environment
variable ``WBC_JAX_ROBOT_PATH`` (``os.pathsep``-separated), then the project's ``models/``
folder next to the installed ``wbc_jax`` package when it exists (a clone). A description
serves the robot names of its ``[source] names`` (glob patterns); a URDF given by path uses
the description whose ``[match]`` joints and links it all has.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import importlib
import importlib.metadata
import os
import re
from pathlib import Path

import numpy as np

from wbc_jax.errors import ModelError, UnknownNameError

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

FORMAT = "wbc-jax robot description 1"
ROBOT_PATH_ENV = "WBC_JAX_ROBOT_PATH"
CONTACT_KINDS = ("foot", "hand")


@dataclasses.dataclass(frozen=True)
class ContactSpec:
    """One contact of the robot with its environment.

    A foot's contact surface is a rectangle ``[x_min, x_max, y_min, y_max]`` (m) in the
    x-y plane of ``frame`` at height ``offset`` (m, in ``frame``); with ``geometry = "mesh"``
    both come from the bottom of ``link``'s mesh when the model is generated. The generator
    adds a site ``name`` at ``(0, 0, offset)`` in ``frame`` with its axes (the frame of the
    contact surface) and a box ``box`` of ``thickness`` on top of the surface. A hand contact
    is the frame ``frame`` itself (``name`` equals it or is a site added the same way).
    """

    name: str
    kind: str
    frame: str
    link: str | None = None
    geometry: str = "rectangle"  # "rectangle" (given) or "mesh" (fitted when generated)
    rectangle: tuple[float, float, float, float] | None = None
    offset: float = 0.0
    thickness: float = 0.01
    box: str | None = None
    geoms: tuple[str, ...] = ()  # collision geoms of the contact (a foot: its box; a hand: its capsules)
    joints: str | None = None  # a hand: the [groups] entry of its arm's joints

    @property
    def box_name(self) -> str:
        return self.box or f"{self.frame}_box"

    @property
    def geom_names(self) -> tuple[str, ...]:
        return self.geoms or ((self.box_name,) if self.kind == "foot" else ())


@dataclasses.dataclass(frozen=True)
class FTSensorEntry:
    """A 6-axis F/T sensor measuring across the fixed joint ``joint`` (URDF conventions)."""

    name: str
    joint: str
    frame: str = "child"
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: str = "child_to_parent"


@dataclasses.dataclass(frozen=True)
class TableScene:
    """The table scene: the table's near edge is under ``support`` capsules, ahead along
    ``forward_frame``'s x axis."""

    forward_frame: str
    support: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class RobotDescription:
    """A robot description (see the module docstring); build it with :func:`read_description`."""

    name: str
    path: Path | None
    doc: str = ""
    names: tuple[str, ...] = ()
    urdf: object = None  # a path, {"call": "module:function", "args": [...]} or {"distribution", "path"}
    listing: str | None = None  # "module:function" returning the robot names of ``names``
    match_joints: tuple[str, ...] = ()
    match_links: tuple[str, ...] = ()
    contacts: tuple[ContactSpec, ...] = ()
    capsule_links: tuple[str, ...] = ()
    skin_margin: float | None = None
    ft_sensors: tuple[FTSensorEntry, ...] = ()
    torque_limits: dict = dataclasses.field(default_factory=dict)
    home: dict = dataclasses.field(default_factory=dict)
    groups: dict = dataclasses.field(default_factory=dict)
    table: TableScene | None = None
    couplings: tuple = ()  # ((name, mechanism, joints, motors, {parameter: value}), ...)
    motors: tuple = ()  # nominal motor table: ((pattern, stall N m, viscous N m s/rad, Coulomb N m), ...)
    controller: dict = dataclasses.field(default_factory=dict)  # {gain: value} defaults of the controller
    crouch: dict = dataclasses.field(default_factory=dict)  # {joint: rad per rad of crouch}

    # -- queries -----------------------------------------------------------------------
    def serves(self, name: str) -> bool:
        return any(fnmatch.fnmatchcase(name, p) for p in self.names)

    def matches(self, urdf) -> bool:
        """Whether a parsed URDF (:class:`wbc_jax.robot.urdf.UrdfRobot`) is this robot."""
        if not (self.match_joints or self.match_links):
            return False
        return all(j in urdf.joints for j in self.match_joints) and all(k in urdf.links for k in self.match_links)

    def feet(self) -> tuple[ContactSpec, ...]:
        return tuple(c for c in self.contacts if c.kind == "foot")

    def hands(self) -> tuple[ContactSpec, ...]:
        return tuple(c for c in self.contacts if c.kind == "hand")

    def expand_joints(self, names_or_groups) -> dict:
        """``{"neck": 0.0, "l_elbow": 0.3}`` or ``("neck", "wrists")`` -> ``{joint: value}``
        (group names expanded through ``[groups]``)."""
        return expand_groups(self.groups, names_or_groups)

    def urdf_path(self, name: str) -> Path:
        """The URDF of robot ``name`` (one of :attr:`names`)."""
        src = self.urdf
        if src is None:
            raise ModelError(f"robot description {self.name!r} ({self.path}) has no [source] urdf")
        if isinstance(src, str):
            p = Path(src.format(name=name))
            if not p.is_absolute() and self.path is not None:
                p = self.path.parent / p
            return p
        if "call" in src:
            fn = _callable(src["call"], self)
            args = [str(a).format(name=name) for a in src.get("args", [])]
            try:
                return Path(fn(*args))
            except (FileNotFoundError, KeyError, ValueError) as e:
                raise ModelError(f"robot {name!r}: {src['call']} cannot give its URDF: {e}") from e
        if "distribution" in src:
            try:
                dist = importlib.metadata.distribution(src["distribution"])
            except importlib.metadata.PackageNotFoundError:
                raise ModelError(f"robot {name!r} needs the package {src['distribution']!r} "
                                 f"(pip install {src['distribution']})") from None
            return Path(dist.locate_file(str(src["path"]).format(name=name)))
        raise ModelError(f"robot description {self.name!r}: [source] urdf must be a path, a 'call' or a "
                         f"'distribution' table, not {src!r}")

    def robot_names(self) -> list[str]:
        """The robot names this description serves that exist (through ``[source] list``)."""
        if self.listing is None:
            return sorted(n for n in self.names if not any(c in n for c in "*?["))
        return sorted(n for n in _callable(self.listing, self)() if self.serves(n))


def expand_groups(groups: dict, names_or_groups) -> dict:
    """``{"group_or_joint": value}`` or names (value 0) -> ``{joint: value}``."""
    if names_or_groups is None:
        return {}
    if not isinstance(names_or_groups, dict):
        names_or_groups = {k: 0.0 for k in names_or_groups}
    out = {}
    for k, v in names_or_groups.items():
        for j in groups.get(k, (k,)):
            out[j] = float(v)
    return out


def _callable(spec: str, desc: RobotDescription):
    mod, _, fn = spec.partition(":")
    try:
        return getattr(importlib.import_module(mod), fn)
    except ModuleNotFoundError:
        raise ModelError(f"robot description {desc.name!r} needs the Python package {mod!r}, which is not "
                         "installed") from None
    except AttributeError:
        raise ModelError(f"robot description {desc.name!r}: {mod!r} has no {fn!r}") from None


# -- reading ----------------------------------------------------------------------------
_TOP_KEYS = {"format", "name", "doc", "source", "match", "contacts", "capsules", "ft_sensors", "torque_limits",
             "home", "groups", "scenes", "couplings", "motors", "controller", "crouch"}
CONTROLLER_KEYS = {"posture_kp"}  # [controller]: the whole-body controller's defaults for this robot


def _check_keys(table: dict, allowed: set, where: str):
    extra = set(table) - allowed
    if extra:
        raise ModelError(f"{where}: unknown key(s) {sorted(extra)}; expected some of {sorted(allowed)}")


def _floats(v, n: int, where: str) -> tuple:
    try:
        out = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise ModelError(f"{where}: expected {n} numbers, got {v!r}") from None
    if len(out) != n:
        raise ModelError(f"{where}: expected {n} numbers, got {len(out)}")
    return out


def _number_table(table: dict, where: str) -> dict:
    out = {}
    for k, v in table.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ModelError(f"{where}.{k}: expected a number, got {v!r}")
        out[k] = float(v)
    return out


def read_description(path: str | os.PathLike) -> RobotDescription:
    """Read and check a description file (see the module docstring for the format)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ModelError(f"robot description not found: {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ModelError(f"{path}: not a valid TOML robot description: {e}") from e
    w = str(path)
    _check_keys(data, _TOP_KEYS, w)
    if data.get("format") != FORMAT:
        raise ModelError(f"{w}: format is {data.get('format')!r}; this version reads {FORMAT!r}")
    if not isinstance(data.get("name"), str) or not data["name"]:
        raise ModelError(f"{w}: 'name' (the robot's name) is missing")
    src = data.get("source", {})
    _check_keys(src, {"names", "urdf", "list"}, f"{w} [source]")
    match = data.get("match", {})
    _check_keys(match, {"joints", "links"}, f"{w} [match]")

    contacts = []
    for i, c in enumerate(data.get("contacts", [])):
        cw = f"{w} contacts[{i}]"
        _check_keys(c, {"name", "kind", "frame", "link", "geometry", "rectangle", "offset", "thickness", "box", "geoms",
                        "joints"}, cw)
        for k in ("name", "kind", "frame"):
            if not isinstance(c.get(k), str):
                raise ModelError(f"{cw}: '{k}' is missing")
        if c["kind"] not in CONTACT_KINDS:
            raise ModelError(f"{cw}: kind {c['kind']!r}; expected one of {CONTACT_KINDS}")
        geometry = c.get("geometry", "rectangle")
        if geometry not in ("rectangle", "mesh"):
            raise ModelError(f"{cw}: geometry {geometry!r}; expected 'rectangle' or 'mesh'")
        rect = None
        if c["kind"] == "foot":
            if geometry == "mesh" and not c.get("link"):
                raise ModelError(f"{cw}: a foot fitted to a mesh needs the 'link' that carries the mesh")
            if geometry == "rectangle":
                if "rectangle" not in c:
                    raise ModelError(f"{cw}: 'rectangle' = [x_min, x_max, y_min, y_max] is missing")
                rect = _floats(c["rectangle"], 4, f"{cw}.rectangle")
                if not (rect[0] < rect[1] and rect[2] < rect[3]):
                    raise ModelError(f"{cw}.rectangle {list(rect)}: needs x_min < x_max and y_min < y_max")
        contacts.append(ContactSpec(name=c["name"], kind=c["kind"], frame=c["frame"], link=c.get("link"),
                                    geometry=geometry, rectangle=rect, offset=float(c.get("offset", 0.0)),
                                    thickness=float(c.get("thickness", 0.01)), box=c.get("box"),
                                    geoms=tuple(c.get("geoms", ())), joints=c.get("joints")))
    names = [c.name for c in contacts]
    if len(set(names)) != len(names):
        raise ModelError(f"{w}: contact names repeat: {names}")

    caps = data.get("capsules", {})
    _check_keys(caps, {"links", "skin_margin"}, f"{w} [capsules]")
    fts = []
    for i, s in enumerate(data.get("ft_sensors", [])):
        sw = f"{w} ft_sensors[{i}]"
        _check_keys(s, {"name", "joint", "frame", "xyz", "rpy", "direction"}, sw)
        if not isinstance(s.get("name"), str) or not isinstance(s.get("joint"), str):
            raise ModelError(f"{sw}: 'name' and 'joint' are required")
        fts.append(FTSensorEntry(s["name"], s["joint"], s.get("frame", "child"),
                                _floats(s.get("xyz", (0, 0, 0)), 3, f"{sw}.xyz"),
                                _floats(s.get("rpy", (0, 0, 0)), 3, f"{sw}.rpy"),
                                s.get("direction", "child_to_parent")))
    groups = {}
    for k, v in data.get("groups", {}).items():
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ModelError(f"{w} [groups].{k}: expected a list of joint names")
        groups[k] = tuple(v)
    table = None
    scenes = data.get("scenes", {})
    _check_keys(scenes, {"table"}, f"{w} [scenes]")
    if "table" in scenes:
        t = scenes["table"]
        _check_keys(t, {"forward_frame", "support"}, f"{w} [scenes.table]")
        table = TableScene(t["forward_frame"], tuple(t["support"]))
    couplings = []
    for i, c in enumerate(data.get("couplings", [])):
        cw = f"{w} couplings[{i}]"
        _check_keys(c, {"name", "mechanism", "joints", "motors", "parameters"}, cw)
        for k in ("name", "mechanism", "joints", "motors"):
            if k not in c:
                raise ModelError(f"{cw}: '{k}' is missing")
        if len(c["joints"]) != len(c["motors"]):
            raise ModelError(f"{cw}: {len(c['joints'])} joints and {len(c['motors'])} motors; a coupled group is square")
        couplings.append((c["name"], c["mechanism"], tuple(c["joints"]), tuple(c["motors"]),
                          _number_table(c.get("parameters", {}), f"{cw}.parameters")))
    motors = []
    for i, m in enumerate(data.get("motors", [])):
        mw = f"{w} motors[{i}]"
        _check_keys(m, {"pattern", "stall", "viscous", "coulomb"}, mw)
        try:
            re.compile(m["pattern"])
            row = (m["pattern"], float(m["stall"]), float(m["viscous"]), float(m["coulomb"]))
        except (KeyError, TypeError, ValueError, re.error) as e:
            raise ModelError(f"{mw}: needs a regular expression 'pattern' and numbers 'stall', 'viscous', "
                             f"'coulomb' ({e})") from None
        if not row[1] > 0 or row[2] < 0 or row[3] < 0:
            raise ModelError(f"{mw}: stall must be positive, viscous and coulomb non-negative, got {row[1:]}")
        motors.append(row)
    controller = data.get("controller", {})
    _check_keys(controller, CONTROLLER_KEYS, f"{w} [controller]")
    controller = _number_table(controller, f"{w} [controller]")
    for k, v in controller.items():
        if not (np.isfinite(v) and v > 0):
            raise ModelError(f"{w} [controller].{k}: {v}; a gain must be finite and positive")
    urdf = src.get("urdf")
    if isinstance(urdf, dict):
        _check_keys(urdf, {"call", "args", "distribution", "path"}, f"{w} [source] urdf")
    return RobotDescription(
        name=data["name"], path=path, doc=data.get("doc", ""), names=tuple(src.get("names", ())), urdf=urdf,
        listing=src.get("list"),
        match_joints=tuple(match.get("joints", ())), match_links=tuple(match.get("links", ())),
        contacts=tuple(contacts), capsule_links=tuple(caps.get("links", ())),
        skin_margin=None if caps.get("skin_margin") is None else float(caps["skin_margin"]), ft_sensors=tuple(fts),
        torque_limits=_number_table(data.get("torque_limits", {}), f"{w} [torque_limits]"),
        home=_number_table(data.get("home", {}), f"{w} [home]"), groups=groups, table=table,
        couplings=tuple(couplings), motors=tuple(motors), controller=controller,
        crouch=_number_table(data.get("crouch", {}), f"{w} [crouch]"))


def check_against_urdf(desc: RobotDescription, urdf) -> None:
    """Raise a :class:`ModelError` naming every description entry the URDF does not have."""
    where = f"robot description {desc.name!r} ({desc.path}) for {urdf.path}"
    for c in desc.contacts:
        for what, name in (("frame", c.frame), ("link", c.link)):
            if name is not None and name not in urdf.links:
                raise UnknownNameError(f"{where}: contact {c.name!r} {what}", name, urdf.links)
    for c in desc.contacts:
        if c.joints is not None and c.joints not in desc.groups:
            raise UnknownNameError(f"{where}: contact {c.name!r} joints (a [groups] entry)", c.joints, desc.groups)
    for link in desc.capsule_links:
        if link not in urdf.links:
            raise UnknownNameError(f"{where}: capsule link", link, urdf.links)
    for s in desc.ft_sensors:
        if s.joint not in urdf.joints:
            raise UnknownNameError(f"{where}: F/T sensor {s.name!r} joint", s.joint, urdf.joints)
        if urdf.joints[s.joint].type != "fixed":
            raise ModelError(f"{where}: F/T sensor {s.name!r} is on joint {s.joint!r}, which is "
                             f"{urdf.joints[s.joint].type}; a sensor measures across a fixed joint")
    for table, what in ((desc.torque_limits, "torque limit"), (desc.home, "home posture"), (desc.crouch, "crouch")):
        for j in table:
            if j not in urdf.joints:
                raise UnknownNameError(f"{where}: {what} joint", j, urdf.joints)
    for j, v in desc.home.items():
        lo, hi = urdf.joints[j].lower, urdf.joints[j].upper
        if lo is not None and hi is not None and lo < hi and not lo <= v <= hi:
            raise ModelError(f"{where}: home posture {j} = {v} rad is outside the joint's range [{lo}, {hi}]")
    for g, joints in desc.groups.items():
        for j in joints:
            if j not in urdf.joints:
                raise UnknownNameError(f"{where}: joint of group {g!r}", j, urdf.joints)
    for gname, mechanism, joints, _, _ in desc.couplings:
        for j in joints:
            if j not in urdf.joints:
                raise UnknownNameError(f"{where}: joint of coupled group {gname!r}", j, urdf.joints)
    for j, v in desc.torque_limits.items():
        if not v > 0:
            raise ModelError(f"{where}: torque limit of {j!r} is {v}; it must be positive")


# -- finding ----------------------------------------------------------------------------
def search_path() -> list[Path]:
    """Directories searched for ``*.toml`` descriptions, in order."""
    dirs = [Path(d) for d in os.environ.get(ROBOT_PATH_ENV, "").split(os.pathsep) if d]
    project = Path(__file__).resolve().parents[2] / "models"
    if project.is_dir():
        dirs.append(project)
    return dirs


def all_descriptions() -> list[RobotDescription]:
    """Every description on :func:`search_path` (the first of a name wins)."""
    seen, out = set(), []
    for d in search_path():
        for p in sorted(d.glob("*.toml")):
            desc = read_description(p)
            if desc.name not in seen:
                seen.add(desc.name)
                out.append(desc)
    return out


def find_description(name: str) -> RobotDescription:
    """The description serving robot ``name`` (a description's own name or one of its
    ``[source] names``)."""
    descs = all_descriptions()
    for d in descs:
        if d.name == name or d.serves(name):
            return d
    known = sorted({d.name for d in descs} | {n for d in descs for n in d.names})
    raise UnknownNameError("robot", name, known)


def description_for_urdf(urdf) -> RobotDescription | None:
    """The description whose ``[match]`` the parsed URDF satisfies, or None."""
    for d in all_descriptions():
        if d.matches(urdf):
            return d
    return None
