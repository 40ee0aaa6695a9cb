"""Inertial-parameter files: the 10 parameters of every body, as human-readable JSON.

Format (``format_version`` 1)::

    {
      "format": "wbc-jax/inertial-parameters",
      "format_version": 1,
      "robot": "iCubGazeboV2_5",
      "convention": "per body [m, m c_x, m c_y, m c_z, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz]: ...",
      "units": {"m": "kg", "mcx": "kg m", ..., "Ixx": "kg m^2", ...},
      "bodies": {
        "root_link": {"m": 5.09, "mcx": -0.021, "mcy": 0.0003, "mcz": 0.44, "Ixx": 0.072, ...},
        ...                                     (every body of the model, robot.body_names)
      },
      "derived": {                              (informational, never read back)
        "root_link": {"com_m": [...], "principal_inertia_at_com_kg_m2": [...],
                      "physically_consistent": true},
        ...
      },
      ...                                       (optional entries, e.g. "identification" diagnostics)
    }

The parameters are those of :attr:`wbc_jax.Robot.inertial_params`: mass, first moment ``m c``
(CoM ``c`` in body axes) and the inertia about the **body origin**, body axes, SI units.

A body is *physically consistent* when its pseudo-inertia ``J = [[Sigma, m c], [m c^T, m]]``
(``Sigma = tr(I)/2 - I``, the second moment of the mass distribution) is positive
semi-definite: positive mass and principal moments about the CoM that are non-negative and
satisfy the triangle inequalities. :func:`load_inertial_parameters` refuses inconsistent
bodies unless asked not to (a model for control or simulation must be physical; a file from
the base-parameter method may not be).

Files are written atomically (a temporary file, then a rename). A file written for another
robot is refused (:class:`RobotMismatchError`), as is a file that lacks bodies of the robot or
names bodies it does not have.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from wbc_jax.errors import WbcError
from wbc_jax._jsonfile import read_json, write_json_atomic

__all__ = ["FORMAT", "FORMAT_VERSION", "PARAMETER_NAMES", "InertialParameterFileError", "RobotMismatchError",
           "physical_consistency", "save_inertial_parameters", "read_inertial_parameters",
           "load_inertial_parameters"]

FORMAT = "wbc-jax/inertial-parameters"
FORMAT_VERSION = 1
PARAMETER_NAMES = ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Ixz", "Iyy", "Iyz", "Izz")
CONVENTION = ("per body [m, m c_x, m c_y, m c_z, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz]: mass, first moment (CoM c in "
              "body axes) and inertia about the body origin, body axes (wbc_jax.Robot.inertial_params)")
UNITS = {"m": "kg", "mcx": "kg m", "mcy": "kg m", "mcz": "kg m", "Ixx": "kg m^2", "Ixy": "kg m^2", "Ixz": "kg m^2",
         "Iyy": "kg m^2", "Iyz": "kg m^2", "Izz": "kg m^2"}


class InertialParameterFileError(WbcError, ValueError):
    """An inertial-parameter file is missing, unreadable, of an unknown format or version, or invalid."""


class RobotMismatchError(InertialParameterFileError):
    """An inertial-parameter file was written for another robot (or another model of it)."""


def physical_consistency(pi, rtol=1e-9) -> dict:
    """Per-body consistency of parameters ``pi`` (n_bodies, 10) (host, NumPy).

    Returns ``{"mass": (n,), "com": (n, 3), "principal_inertia": (n, 3) (ascending, about the
    CoM), "triangle_margin": (n,) min over the three of I_a + I_b - I_c (kg m^2),
    "pseudo_inertia_min_eig": (n,) the smallest eigenvalue of J, "consistent": (n,) bool}``;
    ``consistent`` allows a negative ``triangle_margin``/eigenvalue of ``rtol`` times the
    body's largest principal moment (rounding)."""
    pi = np.asarray(pi, np.float64).reshape(-1, 10)
    out = {k: [] for k in ("mass", "com", "principal_inertia", "triangle_margin", "pseudo_inertia_min_eig",
                           "consistent")}
    for p in pi:
        m, h = p[0], p[1:4]
        Io = np.array([[p[4], p[5], p[6]], [p[5], p[7], p[8]], [p[6], p[8], p[9]]])
        c = h / m if m > 0 else np.full(3, np.nan)
        Ic = Io - m * (np.dot(c, c) * np.eye(3) - np.outer(c, c)) if m > 0 else np.full((3, 3), np.nan)
        w = np.linalg.eigvalsh(Ic) if m > 0 else np.full(3, np.nan)
        tri = float(np.min([w[0] + w[1] - w[2], w[1] + w[2] - w[0], w[0] + w[2] - w[1]])) if m > 0 else np.nan
        Sig = 0.5 * np.trace(Io) * np.eye(3) - Io
        J = np.block([[Sig, h[:, None]], [h[None, :], np.array([[m]])]])
        mineig = float(np.linalg.eigvalsh(J)[0])
        scale = max(float(np.nanmax(np.abs(w))) if m > 0 else 0.0, 1e-300)
        ok = bool(m > 0 and np.all(w >= -rtol * scale) and tri >= -rtol * scale)
        for k, v in zip(out, (m, c, w, tri, mineig, ok)):
            out[k].append(v)
    return {k: np.asarray(v) for k, v in out.items()}


def _robot_name(robot) -> str:
    return robot if isinstance(robot, str) else robot.name


def save_inertial_parameters(path, robot, pi, body_names=None, extra=None) -> Path:
    """Write a parameter file.

    Args:
      path: output ``.json``.
      robot: a ``Robot`` (its name and ``body_names``) or a robot name (then ``body_names``
        is required).
      pi: (n_bodies, 10) parameters in ``body_names`` order; finite.
      extra: more top-level entries (JSON-serializable), e.g. identification diagnostics.
    """
    names = tuple(body_names if body_names is not None else robot.body_names)
    pi = np.asarray(pi, np.float64)
    if pi.shape != (len(names), 10):
        raise InertialParameterFileError(f"parameters must have shape ({len(names)}, 10) for the bodies "
                                         f"{list(names)[:4]}..., got {pi.shape}")
    if len(set(names)) != len(names):
        raise InertialParameterFileError(f"duplicate body names: {sorted({n for n in names if names.count(n) > 1})}")
    bad = [names[i] for i in np.flatnonzero(~np.all(np.isfinite(pi), axis=1))]
    if bad:
        raise InertialParameterFileError(f"non-finite parameters for bodies {bad}")
    cons = physical_consistency(pi)
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "robot": _robot_name(robot), "convention": CONVENTION,
           "units": UNITS,
           "bodies": {n: {k: float(v) for k, v in zip(PARAMETER_NAMES, p)} for n, p in zip(names, pi)},
           "derived": {n: {"com_m": [float(x) for x in cons["com"][i]] if cons["mass"][i] > 0 else None,
                           "principal_inertia_at_com_kg_m2": ([float(x) for x in cons["principal_inertia"][i]]
                                                              if cons["mass"][i] > 0 else None),
                           "physically_consistent": bool(cons["consistent"][i])}
                       for i, n in enumerate(names)}}
    return write_json_atomic(path, doc, InertialParameterFileError, extra)


def read_inertial_parameters(path) -> dict:
    """The validated content of a parameter file (the dict of the module doc)."""
    path, doc = read_json(path, "inertial-parameter file", InertialParameterFileError)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise InertialParameterFileError(f"{path}: not an inertial-parameter file (expected \"format\": {FORMAT!r}, "
                                         f"got {got!r})")
    version = doc.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise InertialParameterFileError(f"{path}: invalid format_version {version!r}")
    if version > FORMAT_VERSION:
        raise InertialParameterFileError(f"{path}: format_version {version} is newer than this reader's "
                                         f"({FORMAT_VERSION})")
    if not isinstance(doc.get("robot"), str) or not doc["robot"]:
        raise InertialParameterFileError(f"{path}: missing robot name")
    bodies = doc.get("bodies")
    if not isinstance(bodies, dict) or not bodies:
        raise InertialParameterFileError(f"{path}: missing 'bodies' table")
    for name, entry in bodies.items():
        if not isinstance(entry, dict):
            raise InertialParameterFileError(f"{path}: body {name!r}: entry must be a table of {list(PARAMETER_NAMES)}")
        missing = [k for k in PARAMETER_NAMES if k not in entry]
        if missing:
            raise InertialParameterFileError(f"{path}: body {name!r}: parameters {missing} missing")
        for k in PARAMETER_NAMES:
            v = entry[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InertialParameterFileError(f"{path}: body {name!r}: {k} = {v!r} is not a finite number")
    return doc


def _model_name(robot) -> str | None:
    m = getattr(robot, "mj_model", None)
    if m is None:
        return None
    return m.names[:m.names.index(b"\0")].decode() or None


def load_inertial_parameters(path, robot, *, require_physical=True) -> np.ndarray:
    """(n_bodies, 10) parameters for ``robot`` (a ``Robot``), in ``robot.body_names`` order.

    Raises :class:`RobotMismatchError` if the file's robot is neither ``robot.name`` nor the
    model name of its MuJoCo model, or if the file's bodies are not exactly the robot's
    (missing or extra bodies are listed); :class:`InertialParameterFileError` for a malformed
    file or, with ``require_physical``, for physically inconsistent bodies (named).
    """
    doc = read_inertial_parameters(path)
    names = {robot.name, _model_name(robot)} - {None}
    if doc["robot"] not in names:
        raise RobotMismatchError(f"{path}: the parameters are for robot {doc['robot']!r}, not {robot.name!r}")
    bodies = doc["bodies"]
    missing = [b for b in robot.body_names if b not in bodies]
    extra = [b for b in bodies if b not in robot.body_names]
    if missing or extra:
        raise RobotMismatchError(f"{path}: the bodies do not match robot {robot.name!r}: missing {missing[:8]}"
                                 f"{' ...' if len(missing) > 8 else ''}, unknown {extra[:8]}"
                                 f"{' ...' if len(extra) > 8 else ''} (a file for another model of the robot, e.g. "
                                 f"with other locked joints?)")
    pi = np.array([[float(bodies[b][k]) for k in PARAMETER_NAMES] for b in robot.body_names])
    if require_physical:
        cons = physical_consistency(pi)
        bad = [robot.body_names[i] for i in np.flatnonzero(~cons["consistent"])]
        if bad:
            raise InertialParameterFileError(
                f"{path}: physically inconsistent parameters for bodies {bad} (non-positive mass, or principal "
                f"inertias violating positivity or the triangle inequalities); fit with the physically consistent "
                f"method, or read them with require_physical=False for analysis only")
    return pi
