"""Inertial-parameter identification from a dataset (paper §3.3.1): base parameters by least
squares and by optax, and a physically consistent fit of every body.

Dataset (``.npz``, :func:`save_dataset` / :func:`load_dataset`)
--------------------------------------------------------------

======================= ============ ============================================================
key                     shape        meaning (SI units)
======================= ============ ============================================================
``time``                (T,)         s, finite, strictly increasing
``joint_names``         (n,) str     every joint of the robot, any order (the arrays' columns)
``joint_positions``     (T, n)       rad (m for a slide joint); checked against the joint
                                     limits (degrees are detected and refused)
``joint_velocities``    (T, n)       rad/s
``joint_accelerations`` (T, n)       rad/s^2, optional: else differentiated from ``time``
                                     (:func:`joint_accelerations_from_time`)
``base_position``       (T, 3)       m, world position of the base (root link) origin
``base_quaternion``     (T, 4)       wxyz, base orientation (normalized on load)
``base_velocity``       (T, 6)       mixed ``[linear (m/s); angular (rad/s)]``: the velocity of the
                                     base origin and the angular velocity, world axes
``base_acceleration``   (T, 6)       their time derivative ``[m/s^2; rad/s^2]``
``generalized_forces``  (T, 6 + n)   optional measurement: base wrench ``[force (N); torque about
                                     the base origin (N m)]``, world axes, then the joint torques
                                     (N m) in ``joint_names`` order: what
                                     :func:`wbc_jax.dynamics.inverse_dynamics` returns
``ft_sensor_names``     (k,) str     optional measurement, with ``ft_measurements``: any subset
                                     of the robot's F/T sensors
``ft_measurements``     (T, k, 6)    ``[force (N); torque (N m)]`` in each sensor's frame with the
                                     URDF's ``measure_direction`` (what
                                     :func:`wbc_jax.estimation.ft_from_mujoco` returns), offsets
                                     removed
``contact_frames``      (c,) str     optional, with ``contact_wrenches``: frames where known
                                     external wrenches act (e.g. measured by force plates)
``contact_wrenches``    (T, c, 6)    ``[force (N); torque (N m)]`` at each frame origin, world axes
======================= ============ ============================================================

At least one measurement is needed. A dataset whose base never moves (base velocity and
acceleration below ``1e-6``, pose constant to ``1e-6``) is a *fixed* (pole) dataset: its base
parameters are those of the fixed condition at that pose (fewer than floating: gravity is
fixed in base axes), see :mod:`identification.base_parameters`. A log from a real pole, whose
IMU shows some motion, can be declared fixed (``condition="fixed"``, ``--condition fixed``):
the base is then taken at its mean pose with zero velocity and acceleration (refused if the
logged motion exceeds 0.1 m/s, rad/s, m/s^2 or rad/s^2).

Bad input (:class:`DatasetError`, naming the culprit): missing keys, wrong shapes or
dtypes, unknown or missing joints and sensors, non-finite rows (listed; or dropped with
``drop_nonfinite``), time not increasing, joint positions outside the limits (with a hint when
they look like degrees), velocities inconsistent with the positions' time derivative by a
unit factor, zero quaternions, fewer samples than the base parameters need (the number
needed is given), and excitation that leaves base parameters undetermined
(:class:`ExcitationError`, with the least-excited combinations).

Fitting
-------
Measurements ``y`` (T samples, the rows of the measured blocks), regressor ``Y`` (exactly
linear, :mod:`identification.base_parameters`), known external wrenches giving a constant
``offset``; each row is divided by its noise standard deviation ``sigma`` (whitening, defaults
of :class:`identification.noise.NoiseModel`). One jitted, chunked pass over the samples
(:func:`regressor_statistics`, batched with ``vmap``) reduces the whole dataset to the
triangular factor ``R`` of the QR decomposition of ``[W Y | W (y - offset)]``, so that for every
``pi``::

    sum_rows ((y - offset - Y pi) / sigma)^2 = || R[:, :p] pi - R[:, p] ||^2      (exact)

and every fit below costs ``O(p^2)`` per iteration, whatever the number of samples.

* :func:`fit_least_squares`: the ordinary least-squares base parameters (SVD of the
  column-normalized base-coordinate factor ``R[:, idx]``; its singular values decide whether the
  excitation determines every base parameter).
* :func:`fit_base_gradient`: the same loss minimized with optax (L-BFGS) in base-parameter
  coordinates (column-normalized), from the CAD base parameters.
* :func:`fit_physical`: every body's 10 parameters through the log-Cholesky parametrization of
  its pseudo-inertia (:func:`pseudo_inertia`, :func:`parameters_from_log_cholesky`):
  ``J = U U^T``, ``U`` upper triangular with an exponentiated diagonal, so that every iterate is
  physically consistent (positive mass, triangle inequalities), minimizing::

      0.5 || R[:, :p] pi(theta) - R[:, p] ||^2  +  prior_weight * sum_b d(J_b, J_b^CAD)

  with the log-det (Bregman) divergence ``d(J, J0) = tr(J0^-1 J) - log det(J0^-1 J) - 4`` of
  the pseudo-inertias: dimensionless, invariant to the choice of body frame and units, zero
  at CAD and ``~ 2 eps^2`` for a uniform relative change ``eps``. In Bayesian terms the default
  ``prior_weight = 1`` is a prior of about 50 % relative standard deviation around CAD, against
  a data term that is half the chi-square of the whitened residuals: it decides the
  parameter combinations the data cannot see (the non-base directions) and barely moves the
  others.

Command line::

    python -m identification.inertial --data FILE.npz --robot iCubGazeboV2_5 --out PARAMS.json

fits (physically consistent by default; ``--method base`` writes the least-squares base
parameters completed by the full set closest to CAD) and writes the parameter file of
:mod:`wbc_jax.robot.parameter_file`, loadable with ``wbc_jax.load_robot(NAME,
parameters=PARAMS.json)``. Bad input exits with status 2 and a message, without touching
``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
import time as _time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from identification.base_parameters import (BLOCKS, IdentificationError, base_parameters, batched_regressor, block_rows,
                                            iterate_chunks, joint_limits, measurement_offset, resolve_blocks)
from identification.noise import NoiseModel
from wbc_jax.robot.parameter_file import physical_consistency, save_inertial_parameters
from wbc_jax import RobotState
from wbc_jax import dynamics as D
from wbc_jax import estimation as E
from wbc_jax.errors import WbcError

__all__ = ["REQUIRED_KEYS", "OPTIONAL_KEYS", "DatasetError", "ExcitationError", "InertialDataset", "save_dataset",
           "load_dataset", "joint_accelerations_from_time", "PreparedData", "prepare_dataset", "RegressorStats",
           "regressor_statistics", "limit_blas_threads", "BaseFit", "fit_least_squares", "fit_base_gradient",
           "pseudo_inertia",
           "parameters_from_pseudo_inertia", "log_cholesky_from_parameters", "parameters_from_log_cholesky",
           "log_det_divergence", "physical_objective", "PhysicalFit", "fit_physical", "predict_measurements",
           "InertialFit", "identify", "write_parameters", "main"]

REQUIRED_KEYS = ("time", "joint_names", "joint_positions", "joint_velocities", "base_position", "base_quaternion",
                 "base_velocity", "base_acceleration")
OPTIONAL_KEYS = ("joint_accelerations", "generalized_forces", "ft_sensor_names", "ft_measurements", "contact_frames",
                 "contact_wrenches")
STRING_KEYS = ("joint_names", "ft_sensor_names", "contact_frames")
FIXED_TOL = 1e-6  # base speed/acceleration and pose spread below which a dataset is "fixed"
FIXED_MAX_MOTION = 0.1  # m/s, rad/s, m/s^2, rad/s^2: the most base motion an explicitly "fixed" dataset may log
LIMIT_TOL = 0.1  # rad beyond a joint limit tolerated (encoder offsets, limit overshoot)


class DatasetError(WbcError, ValueError):
    """A dataset is malformed or implausible: keys, shapes, names, non-finite values, units, size."""


class ExcitationError(DatasetError):
    """The dataset does not excite every base parameter (rank-deficient regressor)."""


# --- the dataset ---------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class InertialDataset:
    """A dataset in memory (NumPy arrays; keys, shapes and units in the module doc)."""

    time: np.ndarray
    joint_names: tuple
    joint_positions: np.ndarray
    joint_velocities: np.ndarray
    base_position: np.ndarray
    base_quaternion: np.ndarray
    base_velocity: np.ndarray
    base_acceleration: np.ndarray
    joint_accelerations: np.ndarray | None = None
    generalized_forces: np.ndarray | None = None
    ft_sensor_names: tuple | None = None
    ft_measurements: np.ndarray | None = None
    contact_frames: tuple | None = None
    contact_wrenches: np.ndarray | None = None

    @property
    def n_samples(self) -> int:
        return int(np.shape(self.time)[0])

    def select(self, rows) -> "InertialDataset":
        """The samples ``rows`` (an index array, a slice or a boolean mask)."""
        kw = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v if (v is None or f.name in STRING_KEYS) else np.asarray(v)[rows]
        return InertialDataset(**kw)


def save_dataset(path, ds: InertialDataset) -> Path:
    """Write ``ds`` as an ``.npz`` with the documented keys (absent optional keys omitted)."""
    out = {}
    for f in dataclasses.fields(ds):
        v = getattr(ds, f.name)
        if v is None:
            continue
        out[f.name] = np.asarray(v, dtype=str) if f.name in STRING_KEYS else np.asarray(v, np.float64)
    path = Path(path)
    np.savez(path, **out)
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


def load_dataset(path) -> InertialDataset:
    """Read a dataset file (keys and string arrays checked; values by :func:`prepare_dataset`)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"dataset file not found: {path}")
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:  # zip/format errors come in several types
        raise DatasetError(f"{path}: not a readable .npz file ({e})") from e
    with z:
        missing = [k for k in REQUIRED_KEYS if k not in z.files]
        if missing:
            raise DatasetError(f"{path}: missing keys {missing} (the file has {sorted(z.files)}; a dataset needs "
                               f"{list(REQUIRED_KEYS)} and at least one of 'generalized_forces' or "
                               f"'ft_sensor_names' + 'ft_measurements')")
        unknown = sorted(set(z.files) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
        if unknown:
            raise DatasetError(f"{path}: unknown keys {unknown} (known: {list(REQUIRED_KEYS + OPTIONAL_KEYS)})")
        try:
            arrays = {k: z[k] for k in z.files}
        except ValueError as e:  # object arrays need pickle
            raise DatasetError(f"{path}: {e} (store names as plain string arrays)") from e
    for k in STRING_KEYS:
        if k in arrays:
            if arrays[k].dtype.kind not in "US":
                raise DatasetError(f"{path}: {k} must be an array of strings, got dtype {arrays[k].dtype}")
            arrays[k] = tuple(str(s) for s in arrays[k].reshape(-1))
    return InertialDataset(**arrays)


def _rows_text(rows, k=6):
    rows = list(rows)
    return ", ".join(map(str, rows[:k])) + (f", ... ({len(rows)} rows)" if len(rows) > k else "")


def segments(time, factor=5.0) -> list:
    """Slices of ``time`` (T,) between gaps longer than ``factor`` times the median step: the
    separate recordings of a dataset made of several trajectories."""
    t = np.asarray(time, np.float64)
    if t.size < 2:
        return [slice(0, t.size)]
    dt = np.diff(t)
    cuts = np.flatnonzero(dt > factor * np.median(dt)) + 1
    edges = [0, *cuts.tolist(), t.size]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]


def joint_accelerations_from_time(time, joint_velocities) -> np.ndarray:
    """(T, n) accelerations by differentiating the velocities (T, n) in ``time`` (T,) s.

    Within each recording (:func:`segments`: a new one starts after a gap of more than five
    median time steps) second-order finite differences on the possibly non-uniform grid
    (``numpy.gradient``, central inside, one-sided second order at the ends). No filtering: a
    noisy velocity gives accelerations with noise ``~ sigma_v / dt``; filter the velocities
    first (zero-phase) or log the accelerations. Needs at least three samples per recording.
    """
    t = np.asarray(time, np.float64)
    v = np.asarray(joint_velocities, np.float64)
    out = np.empty_like(v)
    for sl in segments(t):
        if sl.stop - sl.start < 3:
            raise DatasetError(f"a recording of {sl.stop - sl.start} samples (rows {sl.start}..{sl.stop - 1}) is too "
                               f"short to differentiate the velocities: give joint_accelerations or longer recordings")
        out[sl] = np.gradient(v[sl], t[sl], axis=0, edge_order=2)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class PreparedData:
    """A validated dataset in the robot's order, ready for :func:`regressor_statistics`.

    Attributes:
      states: batched :class:`wbc_jax.RobotState` (T,). accelerations: (T, nv) mixed ``nudot``.
      y: (T, rows) measurements, rows of :func:`identification.base_parameters.block_rows` for
        ``layout`` (robot order; rows of F/T sensors the dataset lacks are zero).
      row_std: (rows,) noise std of each row (``inf`` for rows not used: weight 0).
      blocks: the blocks used. layout: every block the dataset measures (the rows of ``y``;
        the regressor is computed for these, so subsets share one compiled function).
      ft_sensors: measured F/T sensors (robot order).
      contacts: known-wrench contacts (frame origins). contact_wrenches: (T, c, 6) or ``None``.
      condition, base_pose: ``"fixed"`` (with the pole pose) or ``"floating"`` (``None``).
      dropped_rows: rows removed for non-finite values (original numbering).
      accelerations_from_time: the joint accelerations were differentiated.
    """

    states: RobotState
    accelerations: jax.Array
    y: np.ndarray
    row_std: np.ndarray
    blocks: tuple
    layout: tuple
    ft_sensors: tuple
    contacts: tuple
    contact_wrenches: np.ndarray | None
    condition: str
    base_pose: tuple | None
    dropped_rows: tuple
    accelerations_from_time: bool

    @property
    def n_samples(self) -> int:
        return int(self.y.shape[0])

    @property
    def rows_per_sample(self) -> int:
        return int(np.sum(np.isfinite(self.row_std)))


def _as_float(source, key, x, shape):
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.number):
        raise DatasetError(f"{source}: {key} must be numeric, got dtype {a.dtype}")
    if a.shape != shape:
        raise DatasetError(f"{source}: {key} must have shape {shape}, got {a.shape}")
    return a.astype(np.float64)


def prepare_dataset(robot, ds: InertialDataset, *, blocks=None, noise=None, condition="auto", drop_nonfinite=False,
                    check_units=True, source="dataset") -> PreparedData:
    """Validate ``ds`` against ``robot`` and put it in the robot's order (see the module doc).

    Args:
      blocks: measurement blocks to use (default: every block the dataset measures).
      noise: a :class:`identification.noise.NoiseModel` (the row weights; default levels).
      condition: ``"auto"`` (fixed if the base never moves), ``"fixed"`` (the base at its mean
        pose, its logged motion, at most ``FIXED_MAX_MOTION``, ignored) or ``"floating"``.
      drop_nonfinite: remove rows with NaN/inf instead of raising.
      check_units: check joint positions against the limits and velocities against the
        positions' derivative (set False for shuffled samples that are not a trajectory).
    """

    noise = NoiseModel() if noise is None else noise
    if not isinstance(ds, InertialDataset):
        raise DatasetError(f"{source}: expected an InertialDataset, got {type(ds).__name__}")
    t = np.asarray(ds.time)
    if t.ndim != 1 or not np.issubdtype(t.dtype, np.number):
        raise DatasetError(f"{source}: time must be a numeric array of shape (T,), got {t.shape} {t.dtype}")
    t = t.astype(np.float64)
    T = t.shape[0]
    names = tuple(ds.joint_names)
    if len(set(names)) != len(names):
        raise DatasetError(f"{source}: duplicate joint_names {sorted({n for n in names if names.count(n) > 1})}")
    unknown = [j for j in names if j not in robot.joint_names]
    missing = [j for j in robot.joint_names if j not in names]
    if unknown or missing:
        raise DatasetError(f"{source}: joint_names do not match robot {robot.name!r}: unknown {unknown[:8]}, missing "
                           f"{missing[:8]}{' ...' if len(missing) > 8 else ''} (every joint of the model is needed: "
                           f"the model's dynamics depend on all of them)")
    n = len(names)
    perm = np.array([names.index(j) for j in robot.joint_names])
    arr = {}
    for key, shape in (("joint_positions", (T, n)), ("joint_velocities", (T, n)), ("base_position", (T, 3)),
                       ("base_quaternion", (T, 4)), ("base_velocity", (T, 6)), ("base_acceleration", (T, 6))):
        arr[key] = _as_float(source, key, getattr(ds, key), shape)
    if ds.joint_accelerations is not None:
        arr["joint_accelerations"] = _as_float(source, "joint_accelerations", ds.joint_accelerations, (T, n))
    have_gf = ds.generalized_forces is not None
    have_ft = ds.ft_measurements is not None or ds.ft_sensor_names is not None
    if not have_gf and not have_ft:
        raise DatasetError(f"{source}: no measurement: give 'generalized_forces' (T, 6 + n) and/or 'ft_sensor_names' "
                           f"with 'ft_measurements' (T, k, 6)")
    if have_gf:
        arr["generalized_forces"] = _as_float(source, "generalized_forces", ds.generalized_forces, (T, 6 + n))
    ft_names = ()
    if have_ft:
        if ds.ft_measurements is None or ds.ft_sensor_names is None:
            raise DatasetError(f"{source}: 'ft_sensor_names' and 'ft_measurements' go together (missing keys "
                               f"{['ft_sensor_names' if ds.ft_sensor_names is None else 'ft_measurements']})")
        ft_names = tuple(ds.ft_sensor_names)
        bad = [s for s in ft_names if s not in robot.ft_sensor_names]
        if bad or len(set(ft_names)) != len(ft_names):
            raise DatasetError(f"{source}: ft_sensor_names {list(ft_names)} must be distinct sensors of the robot "
                               f"{list(robot.ft_sensor_names)} (unknown: {bad})")
        arr["ft_measurements"] = _as_float(source, "ft_measurements", ds.ft_measurements, (T, len(ft_names), 6))
    contacts, cw = (), None
    if ds.contact_frames is not None or ds.contact_wrenches is not None:
        if ds.contact_frames is None or ds.contact_wrenches is None:
            raise DatasetError(f"{source}: 'contact_frames' and 'contact_wrenches' go together")
        frames = tuple(ds.contact_frames)
        bad = [f for f in frames if f not in robot.frame_names]
        if bad:
            raise DatasetError(f"{source}: unknown contact_frames {bad} for robot {robot.name!r}")
        arr["contact_wrenches"] = _as_float(source, "contact_wrenches", ds.contact_wrenches, (T, len(frames), 6))
        contacts = tuple(E.Contact(f, (0.0, 0.0, 0.0)) for f in frames)

    # non-finite rows
    bad_t = np.flatnonzero(~np.isfinite(t))
    if bad_t.size:
        raise DatasetError(f"{source}: non-finite time at rows {_rows_text(bad_t)}")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        k = back[0]
        raise DatasetError(f"{source}: time is not strictly increasing: time[{k + 1}] = {t[k + 1]!r} <= time[{k}] = "
                           f"{t[k]!r} ({back.size} such steps; sort the samples and remove duplicates)")
    bad = np.zeros(T, bool)
    culprits = []
    for key, a in arr.items():
        nf = ~np.isfinite(a.reshape(T, -1))
        if nf.any():
            culprits.append(key)
            bad |= nf.any(1)
    dropped = ()
    if bad.any():
        rows = np.flatnonzero(bad)
        if not drop_nonfinite:
            raise DatasetError(f"{source}: non-finite values (NaN/inf) at rows {_rows_text(rows)} in {culprits} (fix "
                               f"the dataset or drop those rows)")
        keep = ~bad
        t = t[keep]
        arr = {k: v[keep] for k, v in arr.items()}
        dropped = tuple(int(r) for r in rows)
        T = t.shape[0]
        if T == 0:
            raise DatasetError(f"{source}: every row has non-finite values")

    q = arr["joint_positions"][:, perm]
    qd = arr["joint_velocities"][:, perm]
    if check_units:
        _check_units(robot, source, t, q, qd)
    qn = np.linalg.norm(arr["base_quaternion"], axis=1)
    if np.any(qn < 1e-6):
        raise DatasetError(f"{source}: zero base_quaternion at rows {_rows_text(np.flatnonzero(qn < 1e-6))}")
    if np.any(np.abs(qn - 1) > 0.1):
        raise DatasetError(f"{source}: base_quaternion is not a unit quaternion at rows "
                           f"{_rows_text(np.flatnonzero(np.abs(qn - 1) > 0.1))} (norms {qn[np.abs(qn - 1) > 0.1][:3]})")
    quat = arr["base_quaternion"] / qn[:, None]
    from_time = "joint_accelerations" not in arr
    qdd = joint_accelerations_from_time(t, qd) if from_time else arr["joint_accelerations"][:, perm]

    # condition
    bv, ba, bp = arr["base_velocity"], arr["base_acceleration"], arr["base_position"]
    quat_spread = np.max(np.ptp(quat * np.sign(quat[:, :1] + 1e-30), 0))  # q and -q are one rotation
    still = (np.max(np.abs(bv)) <= FIXED_TOL and np.max(np.abs(ba)) <= FIXED_TOL
             and np.max(np.ptp(bp, 0)) <= FIXED_TOL and quat_spread <= FIXED_TOL)
    if condition == "auto":
        condition = "fixed" if still else "floating"
    if condition not in ("fixed", "floating"):
        raise DatasetError(f"condition must be 'auto', 'fixed' or 'floating', got {condition!r}")
    pose = None
    if condition == "fixed":
        motion = max(np.max(np.abs(bv)), np.max(np.abs(ba)))
        if motion > FIXED_MAX_MOTION:
            raise DatasetError(f"{source}: condition 'fixed' but the base moves (max |base_velocity| "
                               f"{np.max(np.abs(bv)):.3g}, max |base_acceleration| {np.max(np.abs(ba)):.3g}, more than "
                               f"{FIXED_MAX_MOTION}): use condition 'floating'")
        q0 = (quat * np.sign(quat[:, :1] + 1e-30)).mean(0)
        pose = (bp.mean(0), q0 / np.linalg.norm(q0))
        # the pole's base is still: its logged pose noise and motion (IMU) are set to the mean pose and zero
        bp, quat = np.tile(pose[0], (T, 1)), np.tile(pose[1], (T, 1))
        bv, ba = np.zeros_like(bv), np.zeros_like(ba)

    # measurements, robot order
    avail = []
    if have_gf:  # a fixed-base model has no base rows: its base-wrench columns are not used
        avail += ["base_wrench", "joint_torques"] if robot.floating_base else ["joint_torques"]
    if have_ft:
        avail.append("ft")
    blocks = resolve_blocks(tuple(avail) if blocks is None else blocks)
    not_measured = [b for b in blocks if b not in avail]
    if not_measured:
        raise DatasetError(f"{source}: blocks {not_measured} are not measured by this dataset (it has {avail})")
    layout = resolve_blocks(tuple(avail))
    rows = block_rows(robot, layout)
    n_rows = max(s.stop for s in rows.values())
    y = np.zeros((T, n_rows))
    std = np.full(n_rows, np.inf)
    gf_std = noise.generalized_force_std(n)
    if have_gf:
        if robot.floating_base:
            y[:, rows["base_wrench"]] = arr["generalized_forces"][:, :6]
        y[:, rows["joint_torques"]] = arr["generalized_forces"][:, 6:][:, perm]
        if "base_wrench" in blocks:
            std[rows["base_wrench"]] = gf_std[:6]
        if "joint_torques" in blocks:
            std[rows["joint_torques"]] = gf_std[6:]
    measured_ft = ()
    if have_ft:
        sl = rows["ft"]
        measured_ft = tuple(s for s in robot.ft_sensor_names if s in ft_names)
        for k, s in enumerate(robot.ft_sensor_names):
            if s in ft_names:
                y[:, sl.start + 6 * k:sl.start + 6 * k + 6] = arr["ft_measurements"][:, ft_names.index(s)]
                if "ft" in blocks:
                    std[sl.start + 6 * k:sl.start + 6 * k + 6] = noise.ft_std()
    if robot.floating_base:
        acc = np.concatenate([ba, qdd], 1)
        states = RobotState(jnp.asarray(bp), jnp.asarray(quat), jnp.asarray(q), jnp.asarray(bv), jnp.asarray(qd))
    else:
        acc = qdd
        states = RobotState(jnp.zeros((T, 3)), jnp.tile(jnp.array([1.0, 0, 0, 0]), (T, 1)), jnp.asarray(q),
                            jnp.zeros((T, 6)), jnp.asarray(qd))
    if contacts:
        cw = arr["contact_wrenches"]
    return PreparedData(states, jnp.asarray(acc), y, std, blocks, layout, measured_ft, contacts, cw, condition, pose,
                        dropped, from_time)


def _check_units(robot, source, t, q, qd):
    lo, hi = joint_limits(robot)
    out = (q < lo - LIMIT_TOL) | (q > hi + LIMIT_TOL)
    if out.any():
        cols = np.flatnonzero(out.any(0))
        names = [robot.joint_names[j] for j in cols]
        qr = np.deg2rad(q)
        looks_deg = np.all((qr >= lo - LIMIT_TOL) & (qr <= hi + LIMIT_TOL)) and np.max(np.abs(q)) > 2 * np.pi
        worst = int(cols[np.argmax(np.max(np.maximum(lo - q, q - hi)[:, cols], 0))])
        msg = (f"{source}: joint_positions outside the joint limits (by more than {LIMIT_TOL} rad) for "
               f"{names[:6]}{' ...' if len(names) > 6 else ''}: {robot.joint_names[worst]} spans "
               f"[{q[:, worst].min():.4g}, {q[:, worst].max():.4g}] for limits [{lo[worst]:.4g}, {hi[worst]:.4g}] rad")
        if looks_deg:
            msg += "; the values look like degrees (in radians they would be within the limits): convert to radians"
        raise DatasetError(msg)
    # velocities against the positions' time derivative: a unit factor (deg/rad, ms/s) shows as a ratio
    num = den = 0.0
    for sl in segments(t):
        if sl.stop - sl.start < 5:
            continue
        dq = np.gradient(q[sl], t[sl], axis=0, edge_order=2)
        num += float(np.sum(dq * qd[sl]))
        den += float(np.sum(qd[sl] ** 2))
    if den > 0 and np.sqrt(den / q.size) > 1e-3:
        ratio = num / den
        if not 0.5 <= ratio <= 2.0:
            hint = ""
            for f, what in ((180 / np.pi, "velocities in rad/s but positions in degrees?"),
                            (np.pi / 180, "velocities in deg/s?"), (1e-3, "time in ms instead of s?"),
                            (1e3, "time in ks or velocities in mrad/s?")):
                if 0.7 < ratio / f < 1.4:
                    hint = f" ({what})"
            raise DatasetError(f"{source}: joint_velocities are inconsistent with d(joint_positions)/d(time): the "
                               f"least-squares ratio is {ratio:.4g}, expected 1{hint}; pass check_units=False "
                               f"(--no-unit-check) if the samples are not a trajectory")


# --- the sufficient statistic --------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class RegressorStats:
    """``R`` (p + 1, p + 1), upper triangular, of ``[W Y | W (y - offset)]`` (module doc).

    Attributes:
      R: the factor (NumPy, float64). n_samples: samples. n_rows: weighted rows in all.
      blocks, ft_sensors, condition, base_pose: from the :class:`PreparedData`.
      wall_s: time of the pass (compilation included). compile_s: of the first chunk.
    """

    R: np.ndarray
    n_samples: int
    n_rows: int
    blocks: tuple
    ft_sensors: tuple
    condition: str
    base_pose: tuple | None
    wall_s: float = 0.0
    compile_s: float = 0.0

    @property
    def n_parameters(self) -> int:
        return int(self.R.shape[0] - 1)

    def loss(self, pi) -> float:
        """``sum ((y - offset - Y pi) / sigma)^2`` for (n_bodies, 10) parameters (host)."""
        p = self.n_parameters
        r = self.R[:, :p] @ np.asarray(pi, np.float64).reshape(-1) - self.R[:, p]
        return float(r @ r)


@jax.jit
def _qr_update(R, Y, y, w, valid):
    """``R`` of ``[R; W Y | W y]`` for a chunk: Y (c, rows, p), y (c, rows), w (rows,), valid (c,)."""
    M = jnp.concatenate([Y * w[None, :, None], (y * w[None, :])[..., None]], -1) * valid[:, None, None]
    return jnp.linalg.qr(jnp.concatenate([R, M.reshape(-1, M.shape[-1])], 0), mode="r")


@functools.lru_cache(maxsize=16)
def _offset_fn(blocks, contacts):
    def one(r, s, a, c):
        return measurement_offset(r, s, a, blocks, contacts, c)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))


def limit_blas_threads(n=1) -> list:
    """Set the thread count of every OpenBLAS loaded in this process (NumPy's, SciPy's, which
    jaxlib's CPU LAPACK kernels use) to ``n``; returns the libraries changed. Linux, best effort.

    OpenBLAS's threads busy-wait: on a small machine shared with other processes they made the
    QR updates of :func:`regressor_statistics` 10-20 times slower (measured on 2 shared cores);
    the command line and the benchmark call this, a library user may. Setting
    ``OPENBLAS_NUM_THREADS=1`` before NumPy is imported does the same.
    """
    import ctypes

    done = []
    try:
        with open("/proc/self/maps") as f:
            libs = sorted({parts[-1] for parts in (line.split() for line in f)
                           if len(parts) >= 6 and "openblas" in parts[-1].lower()})
    except OSError:
        return done
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                    "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(int(n))
                done.append(path)
                break
    return done


def _require_x64(what):
    if not jax.config.jax_enable_x64:
        raise IdentificationError(f"{what} needs float64: call jax.config.update('jax_enable_x64', True) first")


def regressor_statistics(robot, data: PreparedData, chunk=64) -> RegressorStats:
    """One jitted pass over the samples, ``chunk`` at a time (batched regressors, one QR
    update per chunk, compiled once): the exact sufficient statistic of every fit."""
    _require_x64("inertial identification")
    p = 10 * len(robot.body_names)
    regressor = batched_regressor(data.layout)
    used = np.flatnonzero(np.isfinite(data.row_std))  # rows of unused blocks never enter the QR
    w = jnp.asarray(1.0 / data.row_std[used])
    R = jnp.zeros((p + 1, p + 1))
    T = data.n_samples
    y = jnp.asarray(data.y)
    cw = jnp.asarray(data.contact_wrenches) if data.contacts else None
    t0 = _time.perf_counter()
    compile_s = 0.0
    for i, (s, a, k) in enumerate(iterate_chunks(data.states, data.accelerations, chunk)):
        yc = y[i * chunk:i * chunk + k]
        if k < chunk:
            yc = jnp.concatenate([yc, jnp.zeros((chunk - k,) + yc.shape[1:])], 0)
        if data.contacts:
            cwc = cw[i * chunk:i * chunk + k]
            cwc = jnp.concatenate([cwc, jnp.repeat(cwc[-1:], chunk - k, 0)], 0) if k < chunk else cwc
            yc = yc - _offset_fn(data.layout, data.contacts)(robot, s, a, cwc)
        valid = (jnp.arange(chunk) < k).astype(jnp.float64)
        R = _qr_update(R, regressor(robot, s, a)[:, used], yc[:, used], w, valid)
        if i == 0:
            R.block_until_ready()
            compile_s = _time.perf_counter() - t0
    R = np.asarray(R)
    return RegressorStats(R, T, T * data.rows_per_sample, data.blocks, data.ft_sensors, data.condition, data.base_pose,
                          _time.perf_counter() - t0, compile_s)


# --- base-parameter fits --------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class BaseFit:
    """Base parameters fitted from a :class:`RegressorStats`.

    Attributes:
      pi_b: (r,) base parameters (``BaseParameters.K`` coordinates).
      method: ``"least_squares"`` or ``"gradient"``.
      singular_values: (r,) of the column-normalized base-coordinate regressor, descending.
      rel_std: (r,) standard deviation of each estimate relative to its magnitude
        (``sigma_hat^2 (A^T A)^-1``, ``sigma_hat`` from the residual), least squares only.
      chi2_per_row: whitened residual sum of squares per row (~1 when the noise model is right).
      iterations, converged, wall_s: of the optimizer (``gradient``).
    """

    pi_b: np.ndarray
    method: str
    singular_values: np.ndarray
    chi2_per_row: float
    rel_std: np.ndarray | None = None
    iterations: int = 0
    converged: bool = True
    wall_s: float = 0.0

    @property
    def condition_number(self) -> float:
        s = self.singular_values
        return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def _base_system(stats: RegressorStats, base):
    p = stats.n_parameters
    if base.n_parameters != p:
        raise IdentificationError(f"base parameters for {base.n_parameters} parameters, statistics for {p}")
    A = stats.R[:, :p][:, base.independent]
    r = stats.R[:, p]
    d = np.linalg.norm(A, axis=0)
    return A, r, d


def fit_least_squares(stats: RegressorStats, base, rcond=1e-7) -> BaseFit:
    """Ordinary least squares in base coordinates (the reference solution).

    Raises :class:`ExcitationError` when the column-normalized regressor has a singular value
    below ``rcond`` times the largest (or a base parameter whose column is zero): the data
    do not determine those combinations, and the message names the base parameters that
    dominate the least-excited directions.
    """
    A, r, d = _base_system(stats, base)
    dead = np.flatnonzero(d <= 1e-300)
    ds = np.where(d > 1e-300, d, 1.0)
    As = A / ds
    U, s, Vt = np.linalg.svd(As, full_matrices=False)
    if dead.size or s[-1] < rcond * s[0]:
        weak = np.flatnonzero(s < rcond * s[0])
        involved = set(dead.tolist())
        for k in weak:
            v = np.abs(Vt[k])
            involved.update(np.flatnonzero(v > 0.3 * v.max()).tolist())
        names = base.names()
        bodies = sorted({names[j].split(".")[0] for j in involved})
        raise ExcitationError(
            f"rank-deficient excitation: {weak.size} of the {base.n_base} base parameters ({stats.condition} "
            f"condition, blocks {list(stats.blocks)}) are not determined by the data (singular values below "
            f"{rcond:g} of the largest{'; zero columns' if dead.size else ''}); the least-excited combinations "
            f"involve the bodies {bodies}: move the joints that carry them, with more varied positions, velocities "
            f"and accelerations")
    theta = Vt.T @ ((U.T @ r) / s)
    pi_b = theta / ds
    res = A @ pi_b - r
    chi2 = float(res @ res)  # the last row of R carries the part no parameter can explain
    dof = max(stats.n_rows - base.n_base, 1)
    sig2 = chi2 / dof
    cov_diag = np.sum((Vt.T / s) ** 2, axis=1) / ds ** 2 * sig2
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_std = np.sqrt(cov_diag) / np.abs(pi_b)
    return BaseFit(pi_b, "least_squares", s, chi2 / max(stats.n_rows, 1), rel_std)


def _lbfgs(fun, x0, max_steps, gtol, memory_size=20, patience=20):
    """Minimize ``fun`` with optax L-BFGS (zoom line search) until ``|grad|_inf <= gtol |grad_0|_inf``,
    no decrease for ``patience`` steps, or ``max_steps``. Returns ``(x, steps, converged, value)``."""
    opt = optax.lbfgs(memory_size=memory_size)
    vg = optax.value_and_grad_from_state(fun)
    state0 = opt.init(x0)
    v0, g0 = jax.value_and_grad(fun)(x0)
    g0n = jnp.max(jnp.abs(g0))

    def cond(c):
        k, _, _, gn, _, stall = c
        return (k < max_steps) & (gn > gtol * g0n) & (stall < patience)

    def body(c):
        k, x, state, _, best, stall = c
        value, grad = vg(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=fun)
        x = optax.apply_updates(x, updates)
        improved = value < best
        return (k + 1, x, state, jnp.max(jnp.abs(grad)), jnp.minimum(best, value), jnp.where(improved, 0, stall + 1))

    k, x, _, gn, best, stall = jax.lax.while_loop(cond, body, (0, x0, state0, g0n, jnp.inf, 0))
    return x, k, (gn <= gtol * g0n) | (stall >= patience), best


@functools.partial(jax.jit, static_argnames=("max_steps",))
def _base_gradient_run(As, r, theta0, n_rows, max_steps, gtol):
    def fun(theta):
        e = As @ theta - r
        return (e @ e) / n_rows

    return _lbfgs(fun, theta0, max_steps, gtol)


def fit_base_gradient(stats: RegressorStats, base, x0=None, max_steps=20000, gtol=1e-13) -> BaseFit:
    """Gradient-based fit with optax (L-BFGS) in base-parameter coordinates: minimizes the
    whitened residual sum of squares per row, in the column-normalized coordinates
    ``theta = |A_j| pi_b`` (a diagonal preconditioner), from ``x0`` (base parameters; default
    zero, :func:`identify` starts from CAD, ``base.project(cad)``). Stops when the gradient is
    ``gtol`` times its initial size or the loss stops decreasing (20 steps); ``iterations`` and
    ``converged`` record which."""
    A, r, d = _base_system(stats, base)
    ds = np.where(d > 1e-300, d, 1.0)
    As = A / ds
    theta0 = np.zeros(base.n_base) if x0 is None else np.asarray(x0, np.float64) * ds
    t0 = _time.perf_counter()
    theta, k, conv, _ = _base_gradient_run(jnp.asarray(As), jnp.asarray(r), jnp.asarray(theta0),
                                           float(max(stats.n_rows, 1)), int(max_steps), float(gtol))
    theta = np.asarray(theta)
    wall = _time.perf_counter() - t0
    pi_b = theta / ds
    res = A @ pi_b - r
    s = np.linalg.svd(As, compute_uv=False)
    return BaseFit(pi_b, "gradient", s, float(res @ res) / max(stats.n_rows, 1), None, int(k),
                   bool(conv), wall)


# --- physically consistent parametrization -----------------------------------------------------------------

def pseudo_inertia(pi):
    """(..., 4, 4) pseudo-inertia ``J = [[Sigma, h], [h^T, m]]`` of parameters (..., 10), with
    ``Sigma = tr(I)/2 1 - I`` the second moment of the mass about the body origin (kg m^2)
    and ``h = m c``. ``J`` is positive definite iff the body is physically consistent (strictly)."""
    pi = jnp.asarray(pi)
    m, h = pi[..., 0], pi[..., 1:4]
    I = jnp.stack([jnp.stack([pi[..., 4], pi[..., 5], pi[..., 6]], -1),
                   jnp.stack([pi[..., 5], pi[..., 7], pi[..., 8]], -1),
                   jnp.stack([pi[..., 6], pi[..., 8], pi[..., 9]], -1)], -2)
    Sig = 0.5 * jnp.trace(I, axis1=-2, axis2=-1)[..., None, None] * jnp.eye(3, dtype=pi.dtype) - I
    top = jnp.concatenate([Sig, h[..., :, None]], -1)
    bottom = jnp.concatenate([h, m[..., None]], -1)[..., None, :]
    return jnp.concatenate([top, bottom], -2)


def parameters_from_pseudo_inertia(J):
    """(..., 10) parameters of pseudo-inertias (..., 4, 4): inverse of :func:`pseudo_inertia`."""
    J = jnp.asarray(J)
    Sig = J[..., :3, :3]
    I = jnp.trace(Sig, axis1=-2, axis2=-1)[..., None, None] * jnp.eye(3, dtype=J.dtype) - Sig
    return jnp.stack([J[..., 3, 3], J[..., 0, 3], J[..., 1, 3], J[..., 2, 3], I[..., 0, 0], I[..., 0, 1], I[..., 0, 2],
                      I[..., 1, 1], I[..., 1, 2], I[..., 2, 2]], -1)


_UPPER = np.triu_indices(4, 1)  # (0,1), (0,2), (0,3), (1,2), (1,3), (2,3)


def _U_from_theta(theta):
    diag = jnp.exp(theta[..., :4])
    U = jnp.zeros(theta.shape[:-1] + (4, 4), theta.dtype)
    U = U.at[..., np.arange(4), np.arange(4)].set(diag)
    return U.at[..., _UPPER[0], _UPPER[1]].set(theta[..., 4:])


def parameters_from_log_cholesky(theta):
    """(..., 10) parameters of log-Cholesky coordinates (..., 10) ``[log U_00, log U_11, log U_22,
    log U_33, U_01, U_02, U_03, U_12, U_13, U_23]``: ``J = U U^T`` with ``U`` upper triangular.
    Every ``theta`` gives a physically consistent body (``J`` positive definite); smooth, so
    ``jax.grad`` needs no custom rule. ``m = U_33^2``."""
    U = _U_from_theta(jnp.asarray(theta))
    return parameters_from_pseudo_inertia(U @ jnp.swapaxes(U, -1, -2))


def log_cholesky_from_parameters(pi):
    """(..., 10) log-Cholesky coordinates of strictly physically consistent parameters (...,
    10) (inverse of :func:`parameters_from_log_cholesky`; raises for an inconsistent body on
    the host, NaN under ``jit``). ``U = P chol(P J P) P`` with ``P`` the order reversal."""
    J = pseudo_inertia(pi)
    rev = np.arange(3, -1, -1)
    L = jnp.linalg.cholesky(J[..., rev, :][..., :, rev])
    U = L[..., rev, :][..., :, rev]
    theta = jnp.concatenate([jnp.log(jnp.diagonal(U, axis1=-2, axis2=-1)), U[..., _UPPER[0], _UPPER[1]]], -1)
    try:
        values = np.asarray(theta)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return theta  # traced: NaN marks an inconsistent body
    if not np.all(np.isfinite(values)):
        bad = np.flatnonzero(~np.all(np.isfinite(values).reshape(-1, 10), axis=1))
        raise IdentificationError(f"parameters of bodies (rows) {bad.tolist()} are not strictly physically consistent "
                                  f"(pseudo-inertia not positive definite): no log-Cholesky coordinates")
    return theta


def log_det_divergence(theta, U0_inv, logdet0):
    """(...,) ``d(J, J0) = tr(J0^-1 J) - log det(J0^-1 J) - 4`` with ``J = U U^T`` from ``theta``
    (..., 10), ``U0_inv`` (..., 4, 4) the inverse of the reference factor and ``logdet0`` its
    ``log det J0``: ``tr(J0^-1 J) = |U0^-1 U|_F^2``, ``log det J = 2 sum theta[:4]``."""
    U = _U_from_theta(theta)
    X = U0_inv @ U
    return jnp.sum(X ** 2, axis=(-2, -1)) - (2 * jnp.sum(theta[..., :4], -1) - logdet0) - 4.0


def physical_objective(theta, Rd, r, U0_inv, logdet0, prior_weight, n_rows):
    """``(0.5 |Rd pi(theta) - r|^2 + prior_weight sum_b d_b) / n_rows`` (module doc), ``theta``
    (n_bodies, 10)."""
    pi = parameters_from_log_cholesky(theta).reshape(-1)
    e = Rd @ pi - r
    return (0.5 * (e @ e) + prior_weight * jnp.sum(log_det_divergence(theta, U0_inv, logdet0))) / n_rows


def _physical_fun(flat, shape, Rd, r, U0_inv, logdet0, prior_weight, n_rows):
    return physical_objective(flat.reshape(shape), Rd, r, U0_inv, logdet0, prior_weight, n_rows)


@functools.partial(jax.jit, static_argnames=("shape",))
def _physical_preconditioner(flat, shape, Rd, U0_inv, logdet0, prior_weight, n_rows):
    """``P`` with ``P^T H P = I`` for the Gauss-Newton Hessian ``H`` of the data term plus the exact
    Hessian of the prior at ``flat`` (eigenvalues floored at 1e-14 of the largest)."""
    Jp = jax.jacfwd(lambda t: parameters_from_log_cholesky(t.reshape(shape)).reshape(-1))(flat)
    H = (Jp.T @ (Rd.T @ Rd) @ Jp) / n_rows

    def prior(t):
        return prior_weight * jnp.sum(log_det_divergence(t.reshape(shape), U0_inv, logdet0)) / n_rows

    H = H + jax.hessian(prior)(flat)
    lam, V = jnp.linalg.eigh(0.5 * (H + H.T))
    lam = jnp.maximum(jnp.abs(lam), 1e-14 * jnp.max(jnp.abs(lam)))
    return V / jnp.sqrt(lam)[None, :]


@functools.partial(jax.jit, static_argnames=("shape", "steps"))
def _physical_inner(flat, P, shape, Rd, r, U0_inv, logdet0, prior_weight, n_rows, steps):
    """L-BFGS in ``x`` with ``theta = flat + P x``; returns the new point, steps, objective and
    the preconditioned gradient norm there."""

    def g(x):
        return _physical_fun(flat + P @ x, shape, Rd, r, U0_inv, logdet0, prior_weight, n_rows)

    x, k, _, val = _lbfgs(g, jnp.zeros_like(flat), steps, 0.0)
    new = flat + P @ x
    grad = jax.grad(_physical_fun)(new, shape, Rd, r, U0_inv, logdet0, prior_weight, n_rows)
    return new, k, val, jnp.max(jnp.abs(P.T @ grad))


@dataclasses.dataclass(frozen=True)
class PhysicalFit:
    """Physically consistent parameters (n_bodies, 10), their log-Cholesky coordinates, the
    final objective, the whitened residual per row, and the optimizer's record (L-BFGS steps,
    preconditioner refreshes, convergence, wall time)."""

    parameters: np.ndarray
    theta: np.ndarray
    prior_weight: float
    objective: float
    chi2_per_row: float
    iterations: int
    converged: bool
    wall_s: float
    refreshes: int = 0


def fit_physical(stats: RegressorStats, reference, prior_weight=1.0, x0=None, gtol=1e-9, inner_steps=100,
                 max_refreshes=60) -> PhysicalFit:
    """The physically consistent fit (module doc) with optax L-BFGS in log-Cholesky
    coordinates, from ``x0`` (n_bodies, 10) parameters (default: ``reference``, the CAD
    values, which must be strictly physically consistent).

    The raw coordinates mix kilograms with kilogram square metres, and combinations the data
    determine tightly with ones only the prior decides (curvatures about 1e10 apart on the
    iCub), and the stiff directions, fixed in parameter space, turn as the log-Cholesky
    coordinates move: plain L-BFGS does not converge in 1e4 steps. So L-BFGS runs in
    preconditioned coordinates ``theta = theta_k + P_k x``, ``P_k = V diag(lambda)^-1/2`` from the
    eigen-decomposition of the Gauss-Newton Hessian of the objective at ``theta_k`` (the data
    term through the Jacobian of the parametrization, plus the prior's exact Hessian), for
    ``inner_steps`` steps, after which ``P`` is recomputed at the new point (a *refresh*).
    It stops when the gradient in the current preconditioned coordinates is below ``gtol``
    (a distance to the optimum in units of the local curvature) or after ``max_refreshes``.
    ``iterations`` counts the L-BFGS steps of all refreshes."""
    ref = np.asarray(reference, np.float64)
    p = stats.n_parameters
    if ref.size != p:
        raise IdentificationError(f"reference parameters have {ref.size} entries, the statistics {p}")
    if not prior_weight > 0:
        raise IdentificationError(f"prior_weight must be positive (it decides the unidentifiable combinations), got "
                                  f"{prior_weight}")
    shape = (p // 10, 10)
    theta_ref = log_cholesky_from_parameters(jnp.asarray(ref.reshape(shape)))
    U0_inv = jnp.linalg.inv(_U_from_theta(theta_ref))
    logdet0 = 2 * jnp.sum(theta_ref[:, :4], -1)
    theta = theta_ref if x0 is None else log_cholesky_from_parameters(jnp.asarray(np.asarray(x0).reshape(shape)))
    flat = theta.reshape(-1)
    Rd, r = jnp.asarray(stats.R[:, :p]), jnp.asarray(stats.R[:, p])
    n_rows, w = float(max(stats.n_rows, 1)), float(prior_weight)
    t0 = _time.perf_counter()
    total, converged, val, refreshes = 0, False, float("nan"), 0
    for refreshes in range(1, max_refreshes + 1):
        P = _physical_preconditioner(flat, shape, Rd, U0_inv, logdet0, w, n_rows)
        flat, k, val, gn = _physical_inner(flat, P, shape, Rd, r, U0_inv, logdet0, w, n_rows, int(inner_steps))
        total += int(k)
        if float(gn) <= gtol:
            converged = True
            break
    theta = np.asarray(flat).reshape(shape)
    wall = _time.perf_counter() - t0
    pi = np.asarray(parameters_from_log_cholesky(jnp.asarray(theta)))
    return PhysicalFit(pi, theta, w, float(val), stats.loss(pi) / max(stats.n_rows, 1), total, converged, wall,
                       refreshes)


# --- predictions ----------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=16)
def _predict_fn(blocks, contacts):
    def one(robot, s, a, cw):
        out = []
        if "base_wrench" in blocks or "joint_torques" in blocks:
            ext = {c.link: w for c, w in zip(contacts, cw)} if contacts else None
            tau = D.inverse_dynamics(robot, s, a, ext)
            nb = robot.nv - robot.n_joints
            if "base_wrench" in blocks:
                out.append(tau[:nb])
            if "joint_torques" in blocks:
                out.append(tau[nb:])
        if "ft" in blocks:
            out.append(E.predict_ft(robot, s, a, contacts, cw if contacts else None).reshape(-1))
        return jnp.concatenate(out)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))


def predict_measurements(robot, pi, data: PreparedData, chunk=256) -> np.ndarray:
    """(T, rows) the measurements the model with parameters ``pi`` (n_bodies, 10) predicts for
    the samples of ``data``, through the public dynamics and F/T model (not the regressor)."""
    f = _predict_fn(data.layout, data.contacts)
    r = robot.with_inertial_parameters(jnp.asarray(pi, jnp.float64))
    T = data.n_samples
    cw = jnp.asarray(data.contact_wrenches) if data.contacts else jnp.zeros((T, 0, 6))
    out = []
    for i, (s, a, k) in enumerate(iterate_chunks(data.states, data.accelerations, chunk)):
        c = cw[i * chunk:i * chunk + k]
        if k < chunk:
            c = jnp.concatenate([c, jnp.repeat(c[-1:], chunk - k, 0)], 0) if c.shape[1] else jnp.zeros((chunk, 0, 6))
        out.append(np.asarray(f(r, s, a, c))[:k])
    return np.concatenate(out, 0)


def residual_rms(robot, pi, data: PreparedData) -> dict:
    """RMS of ``measured - predicted`` per kind of row (``"ft_force"`` N, ``"ft_torque"`` N m,
    ``"base_force"``, ``"base_torque"``, ``"joint_torque"``), over the measured rows."""
    res = data.y - predict_measurements(robot, pi, data)
    rows = block_rows(robot, data.layout)
    out = {}
    used = np.isfinite(data.row_std)
    for b, sl in rows.items():
        if b not in data.blocks:
            continue
        idx = np.arange(sl.start, sl.stop)
        if b == "ft":
            kinds = {"ft_force": idx[(np.arange(idx.size) % 6) < 3], "ft_torque": idx[(np.arange(idx.size) % 6) >= 3]}
        elif b == "base_wrench":
            kinds = {"base_force": idx[:3], "base_torque": idx[3:]}
        else:
            kinds = {"joint_torque": idx}
        for k, ii in kinds.items():
            ii = ii[used[ii]]
            if ii.size:
                out[k] = float(np.sqrt(np.mean(res[:, ii] ** 2)))
    return out


# --- the whole identification ------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class InertialFit:
    """Result of :func:`identify`.

    Attributes:
      parameters: (n_bodies, 10) the full set to use (physical fit, or the base parameters
        completed closest to CAD for ``method="base"``).
      method: ``"physical"`` or ``"base"``. base: the :class:`BaseParameters` used.
      least_squares, gradient: the two base fits. physical: the :class:`PhysicalFit` or ``None``.
      stats: the :class:`RegressorStats`. diagnostics: a JSON-ready summary.
    """

    parameters: np.ndarray
    method: str
    base: object
    least_squares: BaseFit
    gradient: BaseFit
    physical: PhysicalFit | None
    stats: RegressorStats
    diagnostics: dict


def min_samples(n_base, rows_per_sample) -> int:
    """The fewest samples whose equations can determine ``n_base`` base parameters."""
    return int(math.ceil(n_base / max(rows_per_sample, 1)))


def identify(robot, dataset, *, method="physical", blocks=None, noise=None, condition="auto", prior_weight=1.0,
             drop_nonfinite=False, check_units=True, rcond=1e-7, source="dataset") -> InertialFit:
    """Fit the inertial parameters of ``robot`` from ``dataset`` (an :class:`InertialDataset`
    or a :class:`PreparedData`). ``robot.inertial_params`` are the CAD reference (prior,
    starting point, completion of the base parameters). See the module doc for the rest."""
    _require_x64("inertial identification")
    if method not in ("physical", "base"):
        raise IdentificationError(f"method must be 'physical' or 'base', got {method!r}")
    data = dataset if isinstance(dataset, PreparedData) else prepare_dataset(
        robot, dataset, blocks=blocks, noise=noise, condition=condition, drop_nonfinite=drop_nonfinite,
        check_units=check_units, source=source)
    base = base_parameters(robot, data.blocks, data.condition, data.base_pose,
                           ft_sensors=data.ft_sensors if "ft" in data.blocks else None)
    need = min_samples(base.n_base, data.rows_per_sample)
    if data.n_samples < need:
        raise DatasetError(f"{source}: {data.n_samples} samples x {data.rows_per_sample} measured rows = "
                           f"{data.n_samples * data.rows_per_sample} equations for {base.n_base} base parameters "
                           f"({data.condition} condition, blocks {list(data.blocks)}): at least {need} samples are "
                           f"needed (and many more in practice: thousands, spread over a rich excitation, for a "
                           f"noisy dataset)")
    stats = regressor_statistics(robot, data)
    ls = fit_least_squares(stats, base, rcond)
    cad = np.asarray(robot.inertial_params, np.float64)
    gd = fit_base_gradient(stats, base, x0=base.project(cad))
    diff = float(np.linalg.norm((gd.pi_b - ls.pi_b) * np.linalg.norm(stats.R[:, :-1][:, base.independent], axis=0))
                 / max(np.linalg.norm(ls.pi_b * np.linalg.norm(stats.R[:, :-1][:, base.independent], axis=0)), 1e-300))
    phys = None
    if method == "physical":
        phys = fit_physical(stats, cad, prior_weight)
        pi = phys.parameters
    else:
        pi = base.representative(ls.pi_b, cad)
    cons = physical_consistency(pi)
    diag = {
        "method": method, "samples": data.n_samples, "dropped_rows": len(data.dropped_rows),
        "blocks": list(data.blocks), "ft_sensors": list(data.ft_sensors), "condition": data.condition,
        "base_pose": None if data.base_pose is None else [list(map(float, data.base_pose[0])),
                                                           list(map(float, data.base_pose[1]))],
        "accelerations_from_time": data.accelerations_from_time,
        "n_parameters": base.n_parameters, "n_base_parameters": base.n_base,
        "excitation_condition_number": ls.condition_number,
        "least_squares_chi2_per_row": ls.chi2_per_row,
        "gradient": {"iterations": gd.iterations, "converged": gd.converged, "wall_s": gd.wall_s,
                     "rel_diff_vs_least_squares": diff},
        "statistics_wall_s": stats.wall_s, "statistics_compile_s": stats.compile_s,
        "noise_std": {k: float(v) for k, v in dataclasses.asdict(noise).items()} if noise is not None else "default",
        "physically_consistent_bodies": int(np.sum(cons["consistent"])), "bodies": int(cons["consistent"].size),
        "residual_rms": residual_rms(robot, pi, data),
    }
    names = base.names()
    diag["base_parameters"] = {
        "note": ("least-squares values of the identifiable combinations pi_b = K pi (identification.base_parameters): "
                 "each is the named standard parameter plus the listed multiples of others; rel_std is the "
                 "standard deviation relative to the value"),
        "values": {names[k]: {"value": float(ls.pi_b[k]),
                              "rel_std": float(ls.rel_std[k]) if np.isfinite(ls.rel_std[k]) else None,
                              "combination": base.describe(k)} for k in range(base.n_base)}}
    if phys is not None:
        diag["physical"] = {"prior_weight": phys.prior_weight, "iterations": phys.iterations,
                            "preconditioner_refreshes": phys.refreshes,
                            "converged": phys.converged, "wall_s": phys.wall_s, "chi2_per_row": phys.chi2_per_row,
                            "base_parameter_rel_diff_vs_least_squares": float(
                                np.linalg.norm(base.project(phys.parameters) - ls.pi_b) / np.linalg.norm(ls.pi_b))}
    return InertialFit(pi, method, base, ls, gd, phys, stats, diag)


def write_parameters(path, robot, fit: InertialFit, extra=None) -> Path:
    """Write ``fit.parameters`` as a parameter file with the fit's diagnostics."""
    ident = dict(fit.diagnostics)
    ident.update(extra or {})
    return save_inertial_parameters(path, robot, fit.parameters, extra={"identification": ident})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m identification.inertial",
                                description="Fit the inertial parameters of a robot from a dataset (.npz).")
    p.add_argument("--data", required=True, help=".npz dataset (keys in the module doc)")
    p.add_argument("--robot", required=True, help="robot name (icub-models name or model path)")
    p.add_argument("--out", required=True, help="output parameter file (.json)")
    p.add_argument("--method", choices=("physical", "base"), default="physical",
                   help="physical: log-Cholesky fit with a prior toward CAD (default); base: least-squares base "
                        "parameters completed by the full set closest to CAD (may be non-physical)")
    p.add_argument("--blocks", default=None, help="comma-separated subset of " + ",".join(BLOCKS))
    p.add_argument("--condition", choices=("auto", "fixed", "floating"), default="auto")
    p.add_argument("--prior-weight", type=float, default=1.0)
    p.add_argument("--ft-force-std", type=float, default=None, help="N (default 0.5)")
    p.add_argument("--ft-torque-std", type=float, default=None, help="N m (default 0.02)")
    p.add_argument("--joint-torque-std", type=float, default=None, help="N m (default 0.05)")
    p.add_argument("--drop-nonfinite", action="store_true", help="drop rows with NaN/inf instead of failing")
    p.add_argument("--no-unit-check", action="store_true", help="skip the joint-limit and velocity/position checks")
    a = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    limit_blas_threads(1)
    from wbc_jax import load_robot

    kw = {k: v for k, v in (("ft_force", a.ft_force_std), ("ft_torque", a.ft_torque_std),
                            ("joint_torque", a.joint_torque_std)) if v is not None}
    noise = NoiseModel(**kw)
    try:
        ds = load_dataset(a.data)
        try:
            robot = load_robot(a.robot)
        except (WbcError, FileNotFoundError, ValueError) as e:
            raise DatasetError(f"cannot load robot {a.robot!r}: {e}") from e
        blocks = None if a.blocks is None else tuple(b.strip() for b in a.blocks.split(",") if b.strip())
        fit = identify(robot, ds, method=a.method, blocks=blocks, noise=noise, condition=a.condition,
                       prior_weight=a.prior_weight, drop_nonfinite=a.drop_nonfinite, check_units=not a.no_unit_check,
                       source=str(a.data))
        write_parameters(a.out, robot, fit, {"dataset": str(a.data)})
    except WbcError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    d = fit.diagnostics
    print(f"wrote {a.out}: {d['bodies']} bodies ({d['physically_consistent_bodies']} physically consistent), "
          f"{d['n_base_parameters']} base parameters ({d['condition']}, {'+'.join(d['blocks'])}), {d['samples']} "
          f"samples, method {d['method']}")
    print("residual RMS: " + ", ".join(f"{k} {v:.4g}" for k, v in d["residual_rms"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
