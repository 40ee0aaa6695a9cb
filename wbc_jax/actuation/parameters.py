"""Motor-parameter files: the coefficients of eq. 3 per motor, as human-readable JSON.

Format (``format_version`` 1)::

    {
      "format": "wbc-jax/motor-parameters",
      "format_version": 1,
      "robot": "iCubGazeboV2_5",
      "model": "V = kt tau + (kvp s(th) + kvn s(-th)) th + (kcp s(th) + kcn s(-th)) sign(th), motor side",
      "units": {"voltage": "pwm_duty", "torque": "N m", "velocity": "rad/s",
                "kt": "voltage/(N m)", "kvp": "voltage s/rad", "kvn": "voltage s/rad",
                "kcp": "voltage", "kcn": "voltage"},
      "transmission": {"torso": {"joints": [...], "motors": [...], "matrix": [[...]], "r": 0.022, "R": 0.04}},
      "motors": {
        "r_knee": {"kt": 0.0167, "kvp": 0.0166, "kvn": 0.0170, "kcp": 0.0171, "kcn": 0.0158},
        "l_knee": {"kt": 0.0168, "kvp": 0.0171, "kvn": null, "kcp": 0.0160, "kcn": null,
                   "unidentified": {"kvn": "never moves in the negative direction ...", "kcn": "..."}},
        ...
      },
      ...   (optional free-form entries, e.g. "fit" diagnostics, are kept as written)
    }

Motor names: a joint's name for an uncoupled joint, the motor name for a coupled group (see
:mod:`wbc_jax.actuation.coupling`). A coefficient that could not be identified is ``null``
with its reason under ``unidentified``; the loader never invents it: it raises
:class:`~wbc_jax.actuation.errors.UnidentifiedCoefficientError`, unless the caller passes
explicit ``fallback`` coefficients (e.g. the nominal ones).

Files are written atomically (a temporary file in the same folder, then a rename), so a
failed write never leaves a truncated file in place of a good one.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from wbc_jax.actuation.errors import (MissingMotorsError, ParameterFileError, RobotMismatchError,
                                      UnidentifiedCoefficientError)
from wbc_jax.actuation.motor import COEFFICIENT_NAMES, MotorCoefficients
from wbc_jax._jsonfile import read_json, write_json_atomic

__all__ = ["FORMAT", "FORMAT_VERSION", "VOLTAGE_UNIT", "save_motor_parameters", "read_motor_parameters",
           "load_motor_parameters"]

FORMAT = "wbc-jax/motor-parameters"
FORMAT_VERSION = 1
VOLTAGE_UNIT = "pwm_duty"
MODEL = ("V = kt tau + (kvp s(th) + kvn s(-th)) th + (kcp s(th) + kcn s(-th)) sign(th), motor side "
         "(Nori et al. 2015, eq. 3)")


def _robot_name(robot) -> str:
    return robot if isinstance(robot, str) else robot.name


def _names(motor_names) -> tuple:
    return tuple(getattr(motor_names, "motor_names", motor_names))


def save_motor_parameters(path, robot, motor_names, coeffs, *, unidentified=None, transmission=None,
                          voltage_unit=VOLTAGE_UNIT, extra=None) -> Path:
    """Write a parameter file.

    Args:
      path: output ``.json`` path.
      robot: the robot's name (or a ``Robot``).
      motor_names: the m motor names (or a ``Transmission``), the order of ``coeffs``.
      coeffs: :class:`MotorCoefficients` (m,) or an array (m, 5); NaN marks an unidentified
        coefficient, which must then have a reason in ``unidentified``.
      unidentified: ``{motor: {coefficient: reason}}``.
      transmission: a ``Transmission`` whose coupled groups are recorded (optional).
      voltage_unit: the command unit the coefficients are expressed in.
      extra: more top-level entries (JSON-serializable), e.g. fit diagnostics.
    """
    names = _names(motor_names)
    x = np.asarray(coeffs.to_array() if isinstance(coeffs, MotorCoefficients) else coeffs, dtype=np.float64)
    if x.shape != (len(names), 5):
        raise ParameterFileError(f"coefficients must have shape ({len(names)}, 5) for motors {list(names)}, "
                                 f"got {x.shape}")
    if len(set(names)) != len(names):
        raise ParameterFileError(f"duplicate motor names: {sorted({m for m in names if names.count(m) > 1})}")
    unidentified = {k: dict(v) for k, v in (unidentified or {}).items()}
    unknown = sorted(set(unidentified) - set(names))
    if unknown:
        raise ParameterFileError(f"'unidentified' names motors {unknown} that are not among {list(names)}")
    motors = {}
    for i, name in enumerate(names):
        why = unidentified.get(name, {})
        bad = sorted(set(why) - set(COEFFICIENT_NAMES))
        if bad:
            raise ParameterFileError(f"motor {name!r}: unknown coefficient names {bad} in 'unidentified'")
        entry = {}
        for k, cname in enumerate(COEFFICIENT_NAMES):
            v = x[i, k]
            if cname in why:
                entry[cname] = None
            elif not np.isfinite(v):
                raise ParameterFileError(f"motor {name!r}: {cname} = {v} is not finite and no reason is given in "
                                         f"'unidentified'")
            else:
                entry[cname] = float(v)
        if entry["kt"] is not None and entry["kt"] <= 0:
            raise ParameterFileError(f"motor {name!r}: kt = {entry['kt']} must be positive")
        if why:
            entry["unidentified"] = {c: str(why[c]) for c in COEFFICIENT_NAMES if c in why}
        motors[name] = entry
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "robot": _robot_name(robot), "model": MODEL,
           "units": {"voltage": voltage_unit, "torque": "N m", "velocity": "rad/s", "kt": "voltage/(N m)",
                     "kvp": "voltage s/rad", "kvn": "voltage s/rad", "kcp": "voltage", "kcn": "voltage"}}
    if transmission is not None and transmission.groups:
        doc["transmission"] = {g.name: g.as_dict() for g in transmission.groups}
    doc["motors"] = motors
    return write_json_atomic(path, doc, ParameterFileError, extra)


def read_motor_parameters(path) -> dict:
    """The validated content of a parameter file (a dict as in the module doc)."""
    path, doc = read_json(path, "motor-parameter file", ParameterFileError)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ParameterFileError(f"{path}: not a motor-parameter file (expected \"format\": {FORMAT!r}, got "
                                 f"{doc.get('format') if isinstance(doc, dict) else type(doc).__name__!r})")
    version = doc.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise ParameterFileError(f"{path}: invalid format_version {version!r}")
    if version > FORMAT_VERSION:
        raise ParameterFileError(f"{path}: format_version {version} is newer than this reader's ({FORMAT_VERSION})")
    if not isinstance(doc.get("robot"), str) or not doc["robot"]:
        raise ParameterFileError(f"{path}: missing robot name")
    motors = doc.get("motors")
    if not isinstance(motors, dict):
        raise ParameterFileError(f"{path}: missing 'motors' table")
    for name, entry in motors.items():
        if not isinstance(entry, dict):
            raise ParameterFileError(f"{path}: motor {name!r}: entry must be a table")
        why = entry.get("unidentified", {})
        for c in COEFFICIENT_NAMES:
            if c not in entry:
                raise ParameterFileError(f"{path}: motor {name!r}: coefficient {c!r} missing")
            v = entry[c]
            if v is None:
                if c not in why:
                    raise ParameterFileError(f"{path}: motor {name!r}: {c} is null without a reason under "
                                             f"'unidentified'")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ParameterFileError(f"{path}: motor {name!r}: {c} = {v!r} is not a finite number")
        if entry["kt"] is not None and entry["kt"] <= 0:
            raise ParameterFileError(f"{path}: motor {name!r}: kt = {entry['kt']} must be positive")
    return doc


def load_motor_parameters(path, robot, motor_names, *, fallback: MotorCoefficients | None = None,
                          dtype=jnp.float64, voltage_unit=VOLTAGE_UNIT, return_report=False):
    """Coefficients (m,) for ``motor_names`` (a sequence or a ``Transmission``) from a file.

    Raises :class:`RobotMismatchError` if the file is for another robot than ``robot`` (a name
    or a ``Robot``), :class:`ParameterFileError` for another voltage unit,
    :class:`MissingMotorsError` (listing them) if motors are absent and
    :class:`UnidentifiedCoefficientError` (with the stored reason) for unidentified ones, unless
    ``fallback`` (m,) coefficients are given: then those entries are taken from it. With
    ``return_report`` also returns ``{motor: [coefficients taken from fallback]}``.
    """
    doc = read_motor_parameters(path)
    want = _robot_name(robot)
    if doc["robot"] != want:
        raise RobotMismatchError(f"{path}: the parameters are for robot {doc['robot']!r}, not {want!r}")
    unit = doc.get("units", {}).get("voltage")
    if unit != voltage_unit:
        raise ParameterFileError(f"{path}: coefficients are in voltage unit {unit!r}, the controller uses "
                                 f"{voltage_unit!r}")
    names = _names(motor_names)
    motors = doc["motors"]
    missing = [m for m in names if m not in motors]
    if missing and fallback is None:
        raise MissingMotorsError(f"{path}: no parameters for {len(missing)} of {len(names)} motors: {missing} "
                                 f"(the file has {list(motors)})", missing)
    fb = None if fallback is None else np.asarray(fallback.to_array(), dtype=np.float64)
    if fb is not None and fb.shape != (len(names), 5):
        raise ParameterFileError(f"fallback coefficients must be for the {len(names)} motors asked for, got shape "
                                 f"{fb.shape}")
    x = np.zeros((len(names), 5))
    report = {}
    for i, name in enumerate(names):
        entry = motors.get(name)
        for k, c in enumerate(COEFFICIENT_NAMES):
            v = None if entry is None else entry[c]
            if v is None:
                if fb is None:
                    raise UnidentifiedCoefficientError(
                        f"{path}: motor {name!r}: {c} was not identified ({entry['unidentified'][c]}); pass "
                        f"fallback coefficients to use other values")
                v = fb[i, k]
                report.setdefault(name, []).append(c)
            x[i, k] = v
    coeffs = MotorCoefficients.from_array(jnp.asarray(x, dtype))
    return (coeffs, report) if return_report else coeffs
