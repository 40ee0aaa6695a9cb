"""Batched closed-loop sweeps: thousands of iCubs over a declarative design, resumable.

    python -m experiments.sweep --design default --size N --out DIR
        [--design FILE.json] [--duration S] [--robot NAME_OR_XML] [--chunk C] [--micro-batch B]
        [--memory-limit BYTES] [--devices K] [--baseline-rollouts R] [--cpu-rollouts R]
        [--fast-compile] [--no-plots] [--plant-impl jax|warp] [--stop-at-fall]

**Design** (JSON; ``default`` is :data:`DEFAULT_DESIGN`)::

    {"name": "...", "experiment": "double_support" | "four_contacts",
     "actuation": "ideal" | "motor", "duration": 4.0, "settle": 1.0, "dtype": "float32",
     "seed": 0, "kind": "grid" | "random", "size": 4096,
     "parameters": {NAME: SPEC, ...},     # the varied parameters
     "fixed": {NAME: VALUE or {"like": NAME, "scale": s}, ...},
     "solver_iterations": 0, "solver_ls_iterations": 0,   # plant solver limits (0: the model's)
     "plant_contacts": "all" | "feet",   # "feet": the plant collides only the soles (double support)
     "knee_bend": 0.0,                   # rad: start and hold a crouched posture (double support)
     "plant_impl": "jax" | "warp",       # MJX implementation of the plant (warp: float32, warp-lang)
     "stop_at_fall": false}              # true: a rollout stops simulating once it has fallen

``NAME`` is a parameter of :data:`experiments.sweep_loop.PARAMETERS` (gains, CoM reference,
controller-model mass and CoM errors, friction, pushes, table height, F/T noise and bias, motor
coefficient errors); parameters not named take their default, except that a ``four_contacts``
design holds the CoM as that experiment does (``com_amplitude`` 0 unless the design varies or
fixes it). Grid ``SPEC``: a list of values,
``{"linspace": [lo, hi]}`` or ``{"logspace": [lo, hi]}`` (geometric), optionally with
``"num"``; axes without ``num`` share the size: their counts multiply to ``size`` divided by the
product of the fixed counts (prime factors spread as evenly as possible: 4096 over three axes is
16 x 16 x 16), and if every axis has its count, ``size`` must be a multiple of the grid and the
grid is repeated with other noise seeds. Random ``SPEC``: ``{"uniform": [lo, hi]}``,
``{"loguniform": [lo, hi]}``, ``{"normal": [mean, std]}`` or ``{"choice": [values]}``, ``size``
draws from ``seed``. Every rollout ``i`` has its noise key ``fold_in(PRNGKey(seed), i)``, so a
rollout's result does not depend on the chunking or the devices.

**Execution.** The rollouts run in *chunks* (the unit stored on disk; ``--chunk``, recorded in
the manifest and kept on resume). A chunk is padded to a multiple of the local device count and
spread over every local device with ``jax.shard_map`` over one ``Mesh`` of the local devices
(batch axis ``"batch"``, ``NamedSharding`` of the inputs); on each device its rows run as
``lax.map`` over ``vmap``-ed micro-batches of ``--micro-batch`` rollouts (default: 8 on the
CPU, where one ``vmap`` over 64 or more closed loops stalls XLA:CPU, the whole shard on an
accelerator). The micro-batch is sized to the device memory: the compiled function's
``memory_analysis()`` (arguments + outputs + temporaries, per device) must fit in 80 % of the
device's ``bytes_limit`` (host memory on the CPU, or ``--memory-limit``); if it does not, or if
a run fails with an out-of-memory error, the micro-batch is halved and the chunk recomputed:
a chunk too large for memory is split, the sweep does not crash.

**Across machines.** Start the same command on every host after
``jax.distributed.initialize()`` (``--distributed``, which calls it with the environment's
coordinator settings: ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` or
a cluster JAX detects, e.g. SLURM), all writing to one shared ``--out``: process ``p`` of ``P``
computes the chunks ``i`` with ``i % P == p`` on its own local devices (its mesh is over
``jax.local_devices()``), and after a barrier (``multihost_utils.sync_global_devices``) process
0 consolidates. There is no scheduler of our own: JAX's runtime gives each process its index.

**Storage** (``DIR``): ``manifest.json`` (design, its hash, ``code_version`` = git commit,
chunking, one entry per run with device, jax version and the chunks it computed, and per chunk
when and by which run it was finished); ``chunks/chunk_NNNNNN.npz`` (columnar: ``index``, every
parameter, every metric of :data:`experiments.sweep_loop.METRICS`) written atomically after
each chunk with a JSON record beside it (``chunk_NNNNNN.json``: rows, timing, sha256 of the
``.npz``); a chunk counts as finished only when both exist and agree, so a sweep killed at any
point resumes with the chunks it had finished and recomputes only the others. Once all are
there: ``results.npz`` (all rows, consolidated), ``summary.json`` (``n_rollouts``,
``success_rate``, ``fell_rate``, ``joint_limit_rate`` (rollouts with ``joint_limit_s > 0``),
``rollouts_per_second``, ``robot_seconds_per_wall_second`` (simulated robot-seconds, see
``stop_at_fall``, over the chunks' run time), ``device``, the table of the most fragile
settings), ``fragile.md`` and the maps ``success_map.png`` and ``com_error_map.png``. Per-chunk ``.npz`` columns (NumPy only) rather than Arrow/Parquet: the
results are a few dozen numeric columns of at most some 10^5 rows, the atomic-rename protocol
needs whole files per chunk anyway, and NumPy is already a dependency.

**Stopping at the fall** (``"stop_at_fall": true``; ``--stop-at-fall``). A rollout that has
fallen (metric ``fell``) stops simulating: from the next control period on, its plant steps
start from a parked state (the initial posture 10 m above the ground, at rest, no torque, no
push), which has no contact and no active constraint, so the constraint solver of a batched
step, which iterates until the slowest rollout of the batch has converged, is no longer held
up by fallen robots (they converge slowly). The metrics of such a rollout stop at the fall
(its minima, maxima, sums and RMS values are those of the control periods up to and
including the fall; ``fell`` and ``fall_time_s`` as without it), and it counts
``fall_time_s`` robot-seconds, not ``duration``, in ``robot_seconds_per_wall_second``
(``summary.json`` also gives ``simulated_robot_seconds``). The MuJoCo C baseline
(:mod:`experiments.sweep_baseline`) stops its rollouts at the fall and counts the same way.
Rollouts that do not fall take the same steps and get the same metrics (checked to 1e-9 in
``tests/sim/test_stop_at_fall.py``).

**Bad input** raises before anything is written: an unknown parameter
(:class:`wbc_jax.errors.UnknownNameError`), an empty or inconsistent design
(:class:`wbc_jax.errors.DesignError`: no parameter varied, an empty value list, a size the grid
does not divide, a parameter both varied and fixed, a value outside its range, F/T noise with
ideal actuation, table height without the table), a results folder of another sweep
(:class:`wbc_jax.errors.ResultsFolderError`; nothing in it is touched).

``--baseline-rollouts R`` also runs the "plain Python loop over MuJoCo C" baseline
(:mod:`experiments.sweep_baseline`) for the first R rollouts of the design, and
``--cpu-rollouts R`` the same batched sweep (the design re-divided for R rollouts); both run on
the CPU in a subprocess with ``JAX_PLATFORMS=cpu`` after the sweep, and go into
``summary.json`` with the speed-ups (``speedup_vs_mujoco_loop``, ``speedup_vs_cpu_sweep``, in
robot-seconds per wall-second).

Timing on the CPU of the development machine (2 shared cores, busy; default design, motor
actuation, float32, micro-batch 8): 1.19 robot-seconds per wall-second for the batched sweep,
2.62 for the MuJoCo C loop; the full default study (4096 x 4 s = 16384 robot-seconds) would
take about 3.8 h there. ``--duration`` shortens the rollouts (the evaluation window starts
after ``settle``).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FORMAT_VERSION = 1

DEFAULT_DESIGN = {
    "name": "double_support: controller mass error x F/T noise x CoM gain",
    "experiment": "double_support",
    "actuation": "motor",
    "duration": 4.0,
    "settle": 1.0,
    "dtype": "float32",
    "seed": 0,
    "kind": "grid",
    "size": 4096,
    "parameters": {
        "mass_error": {"linspace": [-0.3, 0.3]},
        "ft_noise": {"linspace": [0.0, 6.0]},
        "com_omega": {"logspace": [2.0, 16.0]},
    },
    "fixed": {"ft_noise_torque": {"like": "ft_noise", "scale": 0.1}},
}

DESIGN_KEYS = {"name", "experiment", "actuation", "duration", "settle", "dtype", "seed", "kind", "size", "parameters",
               "fixed", "true_motor_seed", "true_motor_spread", "robot", "plots", "solver_iterations",
               "solver_ls_iterations", "plant_contacts", "knee_bend", "plant_impl", "stop_at_fall"}


def _errors():
    from wbc_jax import errors

    return errors


# --- designs --------------------------------------------------------------------------------------


def load_design(src) -> dict:
    """``"default"``, a JSON file path, or a dict -> a design dict (not yet checked)."""
    E = _errors()
    if isinstance(src, dict):
        return copy.deepcopy(src)
    if src == "default":
        return copy.deepcopy(DEFAULT_DESIGN)
    p = Path(src)
    if not p.is_file():
        raise E.DesignError(f"design {src!r}: neither 'default' nor an existing JSON file")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise E.DesignError(f"design file {p}: not valid JSON ({e})") from e


def _factor_counts(total: int, n_axes: int) -> list:
    """Counts of ``n_axes`` axes multiplying to ``total``, as even as the prime factors allow."""
    primes, x, f = [], total, 2
    while f * f <= x:
        while x % f == 0:
            primes.append(f)
            x //= f
        f += 1
    if x > 1:
        primes.append(x)
    counts = [1] * n_axes
    for pr in sorted(primes, reverse=True):
        counts[int(np.argmin(counts))] *= pr
    return sorted(counts, reverse=True)


def _check_value(name, v):
    from experiments.sweep_loop import PARAMETERS

    E = _errors()
    spec = PARAMETERS[name]
    arr = np.asarray(v, np.float64)
    if not np.all(np.isfinite(arr)):
        raise E.DesignError(f"parameter {name!r}: non-finite value(s) {v!r}")
    lo_bad = arr <= spec.low if spec.strict_low else arr < spec.low
    if np.any(lo_bad) or np.any(arr > spec.high):
        op = ">" if spec.strict_low else ">="
        raise E.DesignError(f"parameter {name!r} ({spec.doc}): values must be {op} {spec.low} and <= {spec.high}, "
                            f"got {arr.min():g} .. {arr.max():g}")


def normalize_design(design: dict, size=None, duration=None, robot=None) -> dict:
    """Check a design and return its canonical form (every default filled in, counts resolved);
    raises ``UnknownNameError`` / ``DesignError`` naming the culprit."""
    from experiments.sweep_loop import PARAMETERS

    E = _errors()
    if not isinstance(design, dict):
        raise E.DesignError(f"a design is a JSON object, got {type(design).__name__}")
    unknown = set(design) - DESIGN_KEYS
    if unknown:
        raise E.DesignError(f"unknown design field(s) {sorted(unknown)}; known: {sorted(DESIGN_KEYS)}")
    d = dict(name=str(design.get("name", "sweep")), experiment=design.get("experiment", "double_support"),
             actuation=design.get("actuation", "ideal"), duration=float(design.get("duration", 4.0)),
             settle=float(design.get("settle", 1.0)), dtype=design.get("dtype", "float32"),
             seed=int(design.get("seed", 0)), kind=design.get("kind", "grid"),
             size=int(size if size is not None else design.get("size", 0)),
             true_motor_seed=int(design.get("true_motor_seed", 0)),
             true_motor_spread=float(design.get("true_motor_spread", 0.3)),
             robot=str(robot or design.get("robot", "iCubGazeboV2_5")), plots=design.get("plots"),
             solver_iterations=int(design.get("solver_iterations", 0)),
             solver_ls_iterations=int(design.get("solver_ls_iterations", 0)),
             plant_contacts=design.get("plant_contacts", "all"))
    if d["solver_iterations"] < 0 or d["solver_ls_iterations"] < 0:
        raise E.DesignError("solver_iterations and solver_ls_iterations must be >= 0 (0: the model's own)")
    if d["plant_contacts"] not in ("all", "feet"):
        raise E.DesignError(f"plant_contacts {d['plant_contacts']!r}: 'all' (every collision geom of the scene) "
                            "or 'feet' (the soles only)")
    if d["plant_contacts"] == "feet" and d["experiment"] != "double_support":
        raise E.DesignError(f"plant_contacts 'feet' is for double_support; {d['experiment']} needs the arms' "
                            "contacts with the table")
    bend = design.get("knee_bend", 0.0)
    if isinstance(bend, bool) or not isinstance(bend, (int, float)) or not np.isfinite(bend) or bend < 0:
        raise E.DesignError(f"knee_bend {bend!r}: an angle >= 0 in rad (0: the home posture, straight legs)")
    if bend:  # (absent when 0: the designs written before it keep their hash)
        if d["experiment"] != "double_support":
            raise E.DesignError(f"knee_bend is for double_support; {d['experiment']} starts from its own posture")
        d["knee_bend"] = float(bend)
    from wbc_jax.sim import PLANT_IMPLS

    impl = design.get("plant_impl", "jax")
    if impl not in PLANT_IMPLS:
        raise E.DesignError(f"plant_impl {impl!r}: 'jax' (MJX's JAX implementation) or 'warp' (MuJoCo Warp)")
    if impl != "jax":  # (absent for "jax": the designs written before it keep their hash)
        if d["dtype"] != "float32":
            raise E.DesignError(f"plant_impl {impl!r} runs in float32 (MuJoCo Warp has no float64); "
                                f"the design's dtype is {d['dtype']!r}")
        d["plant_impl"] = impl
    stop = design.get("stop_at_fall", False)
    if not isinstance(stop, bool):
        raise E.DesignError(f"stop_at_fall {stop!r}: true or false")
    if stop:  # (absent when false: the designs written before it keep their hash)
        d["stop_at_fall"] = True
    if duration is not None:
        d["duration"] = float(duration)
    if d["experiment"] not in ("double_support", "four_contacts"):
        raise E.DesignError(f"experiment {d['experiment']!r}: known are 'double_support', 'four_contacts'")
    if d["actuation"] not in ("ideal", "motor"):
        raise E.DesignError(f"actuation {d['actuation']!r}: known are 'ideal', 'motor'")
    if d["dtype"] not in ("float32", "float64"):
        raise E.DesignError(f"dtype {d['dtype']!r}: float32 or float64")
    if d["kind"] not in ("grid", "random"):
        raise E.DesignError(f"kind {d['kind']!r}: 'grid' or 'random'")
    if not d["duration"] > 0 or not d["settle"] >= 0:
        raise E.DesignError(f"duration must be > 0 and settle >= 0, got {d['duration']} and {d['settle']}")
    if not d["duration"] > d["settle"]:
        raise E.DesignError(f"duration {d['duration']} s must exceed settle {d['settle']} s: the metrics are taken "
                            "after settling (lower 'settle' in the design for shorter runs)")
    if d["size"] <= 0:
        raise E.DesignError(f"the sweep is empty: size {d['size']} (give --size N > 0 or a design 'size')")
    params = design.get("parameters", {})
    fixed = design.get("fixed", {}) or {}
    if not isinstance(params, dict) or not params:
        raise E.DesignError("the design varies no parameter: 'parameters' is empty or missing")
    for name in list(params) + list(fixed):
        if name not in PARAMETERS:
            raise E.UnknownNameError("sweep parameter", name, PARAMETERS)
    both = set(params) & set(fixed)
    if both:
        raise E.DesignError(f"parameter(s) {sorted(both)} are both varied and fixed")
    axes = {}
    for name, spec in params.items():
        axes[name] = _normalize_spec(name, spec, d["kind"])
    fx = {}
    for name, v in fixed.items():
        if isinstance(v, dict):
            if set(v) - {"like", "scale"} or "like" not in v or v["like"] not in PARAMETERS:
                raise E.DesignError(f"fixed {name!r}: a number or {{'like': PARAMETER, 'scale': s}}, got {v!r}")
            fx[name] = {"like": v["like"], "scale": float(v.get("scale", 1.0))}
        else:
            _check_value(name, v)
            fx[name] = float(v)
    if d["kind"] == "grid":
        free = [n for n, a in axes.items() if "num" not in a]
        known = int(np.prod([a["num"] for a in axes.values() if "num" in a])) if len(free) < len(axes) else 1
        if free:
            if d["size"] % known:
                raise E.DesignError(f"size {d['size']} is not a multiple of the axes with a count ({known})")
            for n, c in zip(free, _factor_counts(d["size"] // known, len(free))):
                axes[n]["num"] = c
            d["replicates"] = 1
        else:
            if d["size"] % known:
                raise E.DesignError(f"size {d['size']} is not a multiple of the grid's {known} points "
                                    f"({' x '.join(str(a['num']) for a in axes.values())})")
            d["replicates"] = d["size"] // known
        for n, a in axes.items():
            a["values"] = _grid_values(a)
            _check_value(n, a["values"])
    d["parameters"], d["fixed"] = axes, fx
    varied = set(axes) | {n for n, v in fx.items() if isinstance(v, dict) or v != PARAMETERS[n].default}
    if d["experiment"] == "four_contacts" and "com_amplitude" not in axes and "com_amplitude" not in fx:
        fx["com_amplitude"] = 0.0  # the four-contact experiment holds the CoM: no sinusoid unless asked for
    needs_motor = [n for n in sorted(varied) if PARAMETERS[n].needs == "motor"]
    if needs_motor and d["actuation"] != "motor":
        raise E.DesignError(f"{needs_motor} act through the F/T torque estimator and the motors: they need "
                            f"'actuation': 'motor' (ideal actuation never reads the F/T sensors)")
    if "table_height" in varied and d["experiment"] != "four_contacts":
        raise E.DesignError("table_height needs the table: 'experiment': 'four_contacts'")
    return d


def _normalize_spec(name, spec, kind):
    E = _errors()
    if kind == "grid":
        if isinstance(spec, (list, tuple)):
            if len(spec) == 0:
                raise E.DesignError(f"parameter {name!r}: empty list of values")
            _check_value(name, spec)
            return {"values": [float(x) for x in spec], "num": len(spec)}
        if isinstance(spec, dict) and len(set(spec) & {"linspace", "logspace"}) == 1 and \
                not set(spec) - {"linspace", "logspace", "num"}:
            rule = "linspace" if "linspace" in spec else "logspace"
            lo_hi = spec[rule]
            if not (isinstance(lo_hi, (list, tuple)) and len(lo_hi) == 2):
                raise E.DesignError(f"parameter {name!r}: {rule} needs [low, high], got {lo_hi!r}")
            lo, hi = (float(x) for x in lo_hi)
            if rule == "logspace" and not (lo > 0 and hi > 0):
                raise E.DesignError(f"parameter {name!r}: logspace bounds must be > 0, got {lo_hi!r}")
            out = {rule: [lo, hi]}
            if "num" in spec:
                if int(spec["num"]) < 1:
                    raise E.DesignError(f"parameter {name!r}: num must be >= 1, got {spec['num']!r}")
                out["num"] = int(spec["num"])
            return out
        raise E.DesignError(f"parameter {name!r}: a grid axis is a list of values, {{'linspace': [lo, hi]}} or "
                            f"{{'logspace': [lo, hi]}} (optionally with 'num'), got {spec!r}")
    if isinstance(spec, dict) and len(spec) == 1:
        (rule, arg), = spec.items()
        if rule in ("uniform", "loguniform", "normal") and isinstance(arg, (list, tuple)) and len(arg) == 2:
            a, b = float(arg[0]), float(arg[1])
            if rule == "loguniform" and not (a > 0 and b > 0):
                raise E.DesignError(f"parameter {name!r}: loguniform bounds must be > 0, got {arg!r}")
            if rule in ("uniform", "loguniform"):
                _check_value(name, [a, b])
            return {rule: [a, b]}
        if rule == "choice" and isinstance(arg, (list, tuple)):
            if not arg:
                raise E.DesignError(f"parameter {name!r}: empty choice list")
            _check_value(name, arg)
            return {"choice": [float(x) for x in arg]}
    raise E.DesignError(f"parameter {name!r}: a random axis is {{'uniform'|'loguniform'|'normal': [a, b]}} or "
                        f"{{'choice': [values]}}, got {spec!r}")


def _grid_values(a):
    if "values" in a:
        return a["values"]
    if "linspace" in a:
        return np.linspace(*a["linspace"], a["num"]).tolist()
    return np.geomspace(*a["logspace"], a["num"]).tolist()


def expand_design(d: dict) -> dict:
    """The table of a normalized design: ``{name: (n,) float64}`` for every parameter, plus
    ``index`` (n,) int64."""
    from experiments.sweep_loop import PARAMETERS

    E = _errors()
    n = d["size"]
    cols = {}
    names = list(d["parameters"])
    if d["kind"] == "grid":
        grids = np.meshgrid(*[np.asarray(d["parameters"][k]["values"]) for k in names], indexing="ij")
        for k, g in zip(names, grids):
            cols[k] = np.tile(g.reshape(-1), d["replicates"])
    else:
        rng = np.random.default_rng(d["seed"])
        for k in names:
            (rule, arg), = d["parameters"][k].items()
            if rule == "uniform":
                v = rng.uniform(arg[0], arg[1], n)
            elif rule == "loguniform":
                v = np.exp(rng.uniform(np.log(arg[0]), np.log(arg[1]), n))
            elif rule == "normal":
                v = rng.normal(arg[0], arg[1], n)
            else:
                v = np.asarray(arg)[rng.integers(0, len(arg), n)]
            cols[k] = v
            if rule == "normal":
                _check_value(k, v)
    for k, v in d["fixed"].items():
        if not isinstance(v, dict):
            cols[k] = np.full(n, v)
    unresolved = [k for k in PARAMETERS if k not in cols]
    for _ in range(len(PARAMETERS)):
        for k in list(unresolved):
            spec = d["fixed"].get(k)
            src, scale = (spec["like"], spec["scale"]) if isinstance(spec, dict) else (PARAMETERS[k].default, 1.0)
            if isinstance(src, str):
                if src in cols:
                    cols[k] = scale * cols[src]
                    unresolved.remove(k)
            else:
                cols[k] = np.full(n, float(src))
                unresolved.remove(k)
    if unresolved:
        raise E.DesignError(f"circular 'like' references among {unresolved}")
    for k in PARAMETERS:
        _check_value(k, cols[k])
    out = {k: np.asarray(cols[k], np.float64) for k in PARAMETERS}
    out["index"] = np.arange(n, dtype=np.int64)
    return out


def design_hash(d: dict) -> str:
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


# --- storage ---------------------------------------------------------------------------------------


def _atomic_write_bytes(path: Path, data: bytes):
    from wbc_jax._jsonfile import write_bytes_atomic  # here: this module keeps jax unimported until the devices are set

    write_bytes_atomic(path, data)


def _atomic_json(path: Path, obj):
    from wbc_jax._jsonfile import write_report

    write_report(path, obj, indent=1)


def _npz_bytes(cols: dict) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, **cols)
    return buf.getvalue()


def code_version() -> dict:
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip() or None
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                    capture_output=True, text=True, timeout=10).stdout.strip()) if commit else None
    except (OSError, subprocess.SubprocessError):
        commit, dirty = None, None
    return {"commit": commit, "dirty": dirty}


class Store:
    """The results folder of one sweep (see the module doc)."""

    def __init__(self, out, d, n_chunks, chunk_size):
        self.out = Path(out)
        self.chunks_dir = self.out / "chunks"
        self.d, self.n_chunks, self.chunk_size = d, n_chunks, chunk_size
        self.manifest_path = self.out / "manifest.json"

    def chunk_rows(self, i):
        return i * self.chunk_size, min((i + 1) * self.chunk_size, self.d["size"])

    def paths(self, i):
        return self.chunks_dir / f"chunk_{i:06d}.npz", self.chunks_dir / f"chunk_{i:06d}.json"

    def finished(self, i) -> bool:
        npz, rec = self.paths(i)
        if not (npz.is_file() and rec.is_file()):
            return False
        try:
            r = json.loads(rec.read_text())
        except (OSError, json.JSONDecodeError):
            return False
        return r.get("sha256") == hashlib.sha256(npz.read_bytes()).hexdigest() and \
            r.get("rows") == list(self.chunk_rows(i))

    def write_chunk(self, i, cols, record):
        self.chunks_dir.mkdir(parents=True, exist_ok=True)
        npz, rec = self.paths(i)
        data = _npz_bytes(cols)
        _atomic_write_bytes(npz, data)
        record = dict(record, chunk=i, rows=list(self.chunk_rows(i)), sha256=hashlib.sha256(data).hexdigest())
        _atomic_json(rec, record)
        return record

    def read_chunk(self, i):
        with np.load(self.paths(i)[0]) as z:
            return {k: z[k] for k in z.files}

    def record(self, i):
        return json.loads(self.paths(i)[1].read_text())


def open_store(out, d, chunk, n_local_devices, platform, is_writer=True):
    """Create or reopen the results folder; refuse one of another sweep (nothing written)."""
    E = _errors()
    out = Path(out)
    mpath = out / "manifest.json"
    h = design_hash(d)
    if mpath.is_file():
        try:
            man = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise E.ResultsFolderError(f"{mpath}: not a readable manifest ({e}); not touching this folder") from e
        if man.get("format_version") != FORMAT_VERSION or man.get("design_hash") != h:
            old = man.get("design", {})
            diff = sorted(k for k in set(old) | set(d) if old.get(k) != d.get(k))
            raise E.ResultsFolderError(f"{out} holds another sweep (design fields that differ: {diff}); "
                                       f"use another --out or remove it; nothing was written")
        if chunk is not None and chunk != man["chunk_size"]:
            raise E.ResultsFolderError(f"{out}: the sweep was started with --chunk {man['chunk_size']}, not {chunk}; "
                                       f"resume without --chunk or with the same value")
        return Store(out, d, man["n_chunks"], man["chunk_size"]), man
    # a folder holding only the command line's run record (wbc-jax sweep writes it first) is new
    if out.exists() and any(p.name != "run.json" for p in out.iterdir()):
        raise E.ResultsFolderError(f"{out} exists, is not empty and has no manifest.json: not a sweep folder; "
                                   f"nothing was written")
    if chunk is None:
        chunk = default_chunk(d["size"], n_local_devices, platform)
    if chunk < 1:
        raise E.DesignError(f"--chunk must be >= 1, got {chunk}")
    n_chunks = math.ceil(d["size"] / chunk)
    man = dict(format_version=FORMAT_VERSION, design=d, design_hash=h, n_rollouts=d["size"], chunk_size=chunk,
               n_chunks=n_chunks, code_version=code_version(), created_at=time.time(), runs=[], chunks={})
    if is_writer:
        out.mkdir(parents=True, exist_ok=True)
        _atomic_json(mpath, man)
    return Store(out, d, n_chunks, chunk), man


def default_chunk(size, n_dev, platform):
    """Rollouts per stored chunk: on the CPU 8 per device (a chunk takes seconds to minutes);
    on accelerators about a quarter of the sweep (at least 4 chunks to resume from, each
    large enough to fill the device), capped at 8192 per device."""
    if platform == "cpu":
        c = 8 * n_dev
    else:
        c = min(max(size // 4, n_dev), 8192 * n_dev)
    return int(min(size, max(n_dev, (c // n_dev) * n_dev)))


# --- execution ---------------------------------------------------------------------------------------


_CACHE = {}


def check_knee_bend(d):
    """``DesignError`` before anything is written when the design's ``knee_bend`` does not fit
    its robot (a leg joint pushed out of its range, or leg axes other than the iCub's)."""
    import wbc_jax
    from experiments.double_support import bent_knee_posture
    from wbc_jax.errors import DesignError, ModelError

    m = wbc_jax.load_robot(d["robot"], scene="flat").mj_model
    try:
        bent_knee_posture(m, m.key_qpos[0], d["knee_bend"])
    except ModelError as e:
        raise DesignError(f"knee_bend {d['knee_bend']}: {e}") from None


def _base(d):
    from experiments.sweep_loop import BaseSpec, make_base

    spec = BaseSpec(experiment=d["experiment"], robot=d["robot"], duration=d["duration"], actuation=d["actuation"],
                    dtype=d["dtype"], true_motor_seed=d["true_motor_seed"], true_motor_spread=d["true_motor_spread"],
                    settle=d["settle"], solver_iterations=d["solver_iterations"],
                    solver_ls_iterations=d["solver_ls_iterations"], plant_contacts=d.get("plant_contacts", "all"),
                    knee_bend=d.get("knee_bend", 0.0), plant_impl=d.get("plant_impl", "jax"),
                    stop_at_fall=d.get("stop_at_fall", False))
    key = ("base", spec)
    if key not in _CACHE:
        _CACHE[key] = make_base(spec)
    return _CACHE[key]


def device_memory_limit(dev, override=None):
    """Bytes one device may use: ``override``, the device's ``bytes_limit``, or (CPU) the host's
    available memory shared by the local CPU devices."""
    if override:
        return int(override)
    try:
        stats = dev.memory_stats()
    except Exception:  # noqa: BLE001 - backends without memory statistics
        stats = None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    try:
        avail = int(next(line.split()[1] for line in open("/proc/meminfo") if line.startswith("MemAvailable"))) * 1024
    except (OSError, StopIteration):
        avail = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    import jax

    n_cpu = max(1, sum(1 for x in jax.local_devices() if x.platform == dev.platform))
    return avail // n_cpu


class Runner:
    """Compiles and runs chunks of one design on a set of local devices."""

    def __init__(self, d, devices, micro_batch=None, memory_limit=None, fast_compile=False, log=print):
        from jax.sharding import Mesh

        self.d, self.devices = d, list(devices)
        self.mesh = Mesh(np.asarray(self.devices), ("batch",))
        self.platform = self.devices[0].platform
        self.n_dev = len(self.devices)
        self.micro = micro_batch
        self.memory_limit = device_memory_limit(self.devices[0], memory_limit)
        self.fast_compile = fast_compile
        self.log = log
        self.compile_s = 0.0
        self.splits = []
        self.memory = {}
        # MuJoCo Warp on several host CPU devices at once stalls when one call holds more than
        # one world (its CPU kernels run inside the FFI callback): one rollout per vmap there
        self.one_world = d.get("plant_impl", "jax") == "warp" and self.platform == "cpu" and self.n_dev > 1
        if self.one_world and (micro_batch or 1) > 1:
            raise _errors().DesignError(f"--micro-batch {micro_batch}: the warp plant on {self.n_dev} CPU devices takes one "
                             "rollout per vmap (--micro-batch 1), or run it on one device (--devices 1)")

    def _local_fn(self, micro, local_n):
        import jax

        from experiments.sweep_loop import rollout_metrics

        from wbc_jax.sim import plant_for_worlds

        base = _base(self.d)
        # a warp plant's contact pool is shared by the worlds of one vmapped call
        base = dict(base, plant=plant_for_worlds(base["plant"], min(micro, local_n)))
        seed = self.d["seed"]

        def one(a):
            p, i = a
            return rollout_metrics(base, p, jax.random.fold_in(jax.random.PRNGKey(seed), i))

        def local(P, idx):
            if micro >= local_n:
                return jax.vmap(lambda p, i: one((p, i)))(P, idx)
            return jax.lax.map(one, (P, idx), batch_size=micro)

        return local

    def compiled(self, micro, local_n):
        """The compiled chunk function for ``local_n`` rows per device in micro-batches."""
        import jax
        from jax.sharding import NamedSharding, PartitionSpec as PS

        key = ("fn", design_hash(self.d), tuple(str(x) for x in self.devices), micro, local_n, self.fast_compile)
        if key in _CACHE:
            return _CACHE[key]
        from experiments.sweep_loop import PARAMETERS

        dt = np.float64 if self.d["dtype"] == "float64" else np.float32
        n = local_n * self.n_dev
        sh = NamedSharding(self.mesh, PS("batch"))
        fn = jax.jit(jax.shard_map(self._local_fn(micro, local_n), mesh=self.mesh, in_specs=(PS("batch"), PS("batch")),
                                   out_specs=PS("batch"), check_vma=False), in_shardings=(sh, sh), out_shardings=sh)
        args = ({k: jax.ShapeDtypeStruct((n,), dt, sharding=sh) for k in PARAMETERS},
                jax.ShapeDtypeStruct((n,), np.int32, sharding=sh))
        from wbc_jax.sim import FAST_COMPILE_OPTIONS

        t0 = time.perf_counter()
        opts = FAST_COMPILE_OPTIONS if self.fast_compile and self.platform == "cpu" else None
        c = fn.lower(*args).compile(compiler_options=opts) if opts else fn.lower(*args).compile()
        dt_c = time.perf_counter() - t0
        self.compile_s += dt_c
        mem = None
        try:
            ma = c.memory_analysis()
            mem = int(ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
                      + ma.generated_code_size_in_bytes - ma.alias_size_in_bytes)
        except Exception:  # noqa: BLE001 - a backend without memory analysis
            pass
        self.memory[(micro, local_n)] = mem
        self.log(f"compiled {n} rollouts ({self.n_dev} device(s) x {local_n}, micro-batch {micro}) in {dt_c:.1f} s; "
                 f"memory per device {mem / 2 ** 20 if mem else float('nan'):.1f} MiB of "
                 f"{self.memory_limit / 2 ** 20:.0f} MiB")
        _CACHE[key] = (c, sh, mem)
        return _CACHE[key]

    def _plan(self, rows):
        local_n = math.ceil(rows / self.n_dev)
        micro = self.micro or (1 if self.one_world else 8 if self.platform == "cpu" else local_n)
        micro = max(1, min(micro, local_n))
        local_n = math.ceil(local_n / micro) * micro
        return micro, local_n

    def run_chunk(self, table, lo, hi):
        """Metrics (host NumPy columns) of rows ``lo:hi`` of the design table."""
        import jax

        from experiments.sweep_loop import PARAMETERS

        rows = hi - lo
        micro, local_n = self._plan(rows)
        while True:
            c, sh, mem = self.compiled(micro, local_n)
            if mem is not None and mem > 0.8 * self.memory_limit and micro > 1:
                self.splits.append(dict(micro=micro, bytes=mem, limit=self.memory_limit))
                self.log(f"micro-batch {micro} needs {mem / 2 ** 20:.1f} MiB per device > 80 % of "
                         f"{self.memory_limit / 2 ** 20:.1f} MiB: splitting")
                micro = max(1, micro // 2)
                local_n = math.ceil(math.ceil(rows / self.n_dev) / micro) * micro
                self.micro = micro
                continue
            n = local_n * self.n_dev
            pad = np.minimum(np.arange(lo, lo + n), hi - 1)  # padding repeats the last row
            dt = np.float64 if self.d["dtype"] == "float64" else np.float32
            P = {k: jax.device_put(table[k][pad].astype(dt), sh) for k in PARAMETERS}
            idx = jax.device_put(table["index"][pad].astype(np.int32), sh)
            try:
                t0 = time.perf_counter()
                out = jax.block_until_ready(c(P, idx))
                run_s = time.perf_counter() - t0
            except Exception as e:  # noqa: BLE001 - out of device memory at run time
                msg = str(e)
                if micro > 1 and ("RESOURCE_EXHAUSTED" in msg or "out of memory" in msg.lower()):
                    self.splits.append(dict(micro=micro, error=msg[:200]))
                    self.log(f"out of memory at micro-batch {micro}: splitting")
                    micro //= 2
                    local_n = math.ceil(math.ceil(rows / self.n_dev) / micro) * micro
                    self.micro = micro
                    continue
                raise
            res = {k: np.asarray(v)[:rows] for k, v in out.items()}
            return res, run_s, dict(micro_batch=micro, rows_per_device=local_n, padded=n - rows)


def _progress(done, total, rollouts, rate, eta, width=30):
    fill = int(width * done / max(total, 1))
    bar = "#" * fill + "." * (width - fill)
    sys.stdout.write(f"\r[{bar}] {done}/{total} chunks  {rollouts} rollouts  {rate:8.2f} rollouts/s  "
                     f"ETA {eta:7.0f} s")
    sys.stdout.flush()
    if done == total:
        sys.stdout.write("\n")


class InjectedFailure(RuntimeError):
    """Raised by ``run_sweep(fail_after=k)`` after ``k`` chunks (tests of the resume)."""


def run_sweep(design="default", size=None, out="results/sweep", *, duration=None, robot=None, chunk=None,
              micro_batch=None, memory_limit=None, devices=None, fast_compile=False, plots=True, fail_after=None,
              baseline_rollouts=0, cpu_rollouts=0, quiet=False, pause_after_chunk=0.0) -> dict:
    """Run (or resume) a sweep; returns the summary (also written to ``out/summary.json``)."""
    raw = load_design(design)
    d = normalize_design(raw, size=size, duration=duration, robot=robot)
    table = expand_design(d)
    raw = dict(raw, size=d["size"], duration=d["duration"], robot=d["robot"])
    if d.get("knee_bend"):
        check_knee_bend(d)
    if d.get("plant_impl", "jax") == "warp":
        from wbc_jax.sim import warp_unavailable

        if warp_unavailable():
            raise _errors().DesignError(f"plant_impl 'warp': {warp_unavailable()}")
    import jax

    if d["dtype"] == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    log = (lambda *a, **k: None) if quiet else (lambda *a, **k: print(*a, **k, flush=True))  # noqa: E731
    pid, nproc = jax.process_index(), jax.process_count()
    devs = list(devices) if devices is not None else jax.local_devices()
    if nproc > 1:  # process 0 creates or checks the folder first, the others then read its manifest
        from jax.experimental import multihost_utils

        if pid == 0:
            open_store(out, d, chunk, len(devs), devs[0].platform)
        multihost_utils.sync_global_devices("wbc_jax sweep: manifest written")
    store, man = open_store(out, d, chunk, len(devs), devs[0].platform, is_writer=(pid == 0))
    todo = [i for i in range(store.n_chunks) if i % nproc == pid and not store.finished(i)]
    run_id = len(man["runs"])
    run_rec = dict(run=run_id, process=pid, n_processes=nproc, started_at=time.time(), device=devs[0].device_kind,
                   platform=devs[0].platform, n_devices=len(devs), jax=jax.__version__, code_version=code_version(),
                   chunks_computed=[])
    if man.get("code_version", {}).get("commit") != run_rec["code_version"]["commit"]:
        log(f"note: code version {run_rec['code_version']} differs from the sweep's first run {man['code_version']}")
    if pid == 0:
        man["runs"].append(run_rec)
        _atomic_json(store.manifest_path, man)
    log(f"sweep {d['name']!r}: {d['size']} rollouts of {d['duration']} s in {store.n_chunks} chunks of "
        f"{store.chunk_size}; {store.n_chunks - len(todo)} already finished, {len(todo)} to run on "
        f"{len(devs)} x {devs[0].device_kind}")
    runner = None
    t_start = time.perf_counter()
    done_rollouts, run_total = 0, 0.0
    for n_done, i in enumerate(todo):
        if runner is None:
            runner = Runner(d, devs, micro_batch, memory_limit, fast_compile, log)
        lo, hi = store.chunk_rows(i)
        res, run_s, info = runner.run_chunk(table, lo, hi)
        cols = {k: table[k][lo:hi] for k in table}
        cols.update(res)
        rec = store.write_chunk(i, cols, dict(finished_at=time.time(), run=run_id, process=pid, run_s=run_s,
                                              n_rollouts=hi - lo, device=devs[0].device_kind, n_devices=len(devs),
                                              **info))
        run_total += run_s
        done_rollouts += hi - lo
        if pid == 0:
            run_rec["chunks_computed"].append(i)
            man["chunks"][str(i)] = {k: rec[k] for k in ("finished_at", "run", "process", "run_s", "n_rollouts")}
            run_rec.update(compile_s=runner.compile_s, splits=runner.splits, memory_bytes_per_device={
                f"{a}x{b}": v for (a, b), v in runner.memory.items()})
            _atomic_json(store.manifest_path, man)
        if not quiet:
            rate = done_rollouts / max(run_total, 1e-9)
            left = sum(min(store.chunk_size, d["size"] - j * store.chunk_size) for j in todo[n_done + 1:])
            _progress(store.n_chunks - len(todo) + n_done + 1, store.n_chunks, done_rollouts, rate, left / rate)
        if pause_after_chunk:
            time.sleep(pause_after_chunk)
        if fail_after is not None and n_done + 1 >= fail_after:
            raise InjectedFailure(f"injected failure after {n_done + 1} chunk(s)")
    if nproc > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("wbc_jax sweep: all chunks written")
    if pid != 0:
        return {}
    missing = [i for i in range(store.n_chunks) if not store.finished(i)]
    if missing:
        raise _errors().ResultsFolderError(f"{store.out}: chunks {missing[:10]} are missing after the run")
    for i in range(store.n_chunks):  # records of other processes
        if str(i) not in man["chunks"]:
            r = store.record(i)
            man["chunks"][str(i)] = {k: r[k] for k in ("finished_at", "run", "process", "run_s", "n_rollouts")}
    run_rec["finished_at"] = time.time()
    run_rec["wall_s"] = time.perf_counter() - t_start
    _atomic_json(store.manifest_path, man)
    summary = consolidate(store, man, plots=plots)
    extra = {}
    if cpu_rollouts:
        extra["cpu_sweep"] = cpu_throughput(raw, cpu_rollouts, store.out, log)
    if baseline_rollouts:
        extra["mujoco_loop_baseline"] = cpu_baseline(raw, baseline_rollouts, store.out, log)
    if extra:
        rs = summary["robot_seconds_per_wall_second"]
        if "cpu_sweep" in extra:
            extra["speedup_vs_cpu_sweep"] = rs / extra["cpu_sweep"]["robot_seconds_per_wall_second"]
        if "mujoco_loop_baseline" in extra:
            extra["speedup_vs_mujoco_loop"] = rs / extra["mujoco_loop_baseline"]["robot_seconds_per_wall_second"]
        summary.update(extra)
        _atomic_json(store.out / "summary.json", summary)
    log(json.dumps({k: v for k, v in summary.items() if k in SHOWN}, indent=1))
    log(summary["fragile_table"])
    return summary


SHOWN = ("n_rollouts", "success_rate", "fell_rate", "joint_limit_rate", "joint_limits", "plant_diverged_rollouts",
         "rollouts_per_second", "stop_at_fall", "simulated_robot_seconds", "robot_seconds_per_wall_second", "run_s",
         "compile_s", "wall_s_last_run", "device", "n_devices", "jax", "dtype", "cpu_sweep", "speedup_vs_cpu_sweep", "mujoco_loop_baseline", "speedup_vs_mujoco_loop")


def _cpu_subprocess(module, args, log):
    """Run ``python -m module args`` on the CPU only (``JAX_PLATFORMS=cpu``), in this tree."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parent.parent)] +
                                        ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", module] + [str(a) for a in args], env=env, capture_output=True, text=True)
    if r.returncode:
        log(r.stdout[-2000:] + r.stderr[-3000:])
        raise RuntimeError(f"{module} on the CPU failed (exit {r.returncode})")
    return time.perf_counter() - t0


def cpu_throughput(raw, n, out, log):
    """The same design's batched sweep on this host's CPU (a separate process with
    ``JAX_PLATFORMS=cpu``), ``n`` rollouts (the grid re-divided for ``n``), after compilation.
    Its plant is MJX's JAX implementation whatever the design's ``plant_impl`` (MuJoCo Warp is
    for NVIDIA GPUs; on a CPU its kernels run one launch at a time)."""
    import shutil

    folder = Path(out) / "cpu_sweep"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    raw = {k: v for k, v in raw.items() if k != "plant_impl"}
    (folder / "design.json").write_text(json.dumps(dict(raw, size=int(n))))
    wall = _cpu_subprocess("experiments.sweep", ["--design", folder / "design.json", "--out", folder / "run",
                                                 "--no-plots"], log)
    s = json.loads((folder / "run" / "summary.json").read_text())
    res = {k: s[k] for k in ("n_rollouts", "run_s", "compile_s", "device", "n_devices", "jax", "rollouts_per_second",
                             "robot_seconds_per_wall_second", "chunk_size")}
    res["process_wall_s"] = wall
    res["plant_impl"] = "jax"
    log(f"CPU sweep: {res['n_rollouts']} rollouts, {res['robot_seconds_per_wall_second']:.3f} robot-s/wall-s")
    return res


def cpu_baseline(raw, n, out, log):
    """:mod:`experiments.sweep_baseline` for the first ``n`` rollouts, CPU only (its plant is
    MuJoCo C, so the design's ``plant_impl`` does not reach it)."""
    folder = Path(out) / "cpu_baseline"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "design.json").write_text(json.dumps({k: v for k, v in raw.items() if k != "plant_impl"}))
    _cpu_subprocess("experiments.sweep_baseline", ["--design", folder / "design.json", "--rollouts", int(n),
                                                   "--out", folder / "baseline.json"], log)
    res = json.loads((folder / "baseline.json").read_text())
    log(f"MuJoCo C loop baseline: {res['robot_seconds_per_wall_second']:.3f} robot-s/wall-s")
    return res


# --- consolidation, summary, plots --------------------------------------------------------------------


def consolidate(store: Store, man: dict, plots=True) -> dict:
    from experiments.sweep_loop import METRICS, PARAMETERS

    d = store.d
    parts = [store.read_chunk(i) for i in range(store.n_chunks)]
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.argsort(cols["index"])
    cols = {k: v[order] for k, v in cols.items()}
    if not np.array_equal(cols["index"], np.arange(d["size"])):
        raise _errors().ResultsFolderError(f"{store.out}: the chunks do not hold rollouts 0..{d['size'] - 1} once each")
    _atomic_write_bytes(store.out / "results.npz", _npz_bytes(cols))
    recs = [store.record(i) for i in range(store.n_chunks)]
    run_s = float(sum(r["run_s"] for r in recs))
    last = man["runs"][-1] if man["runs"] else {}
    varied = list(d["parameters"])
    simulated = float(np.sum(simulated_seconds(d, cols)))
    fragile = fragile_settings(cols, varied)
    summary = dict(
        name=d["name"], n_rollouts=int(d["size"]), success_rate=float(np.mean(cols["success"])),
        fell_rate=float(np.mean(cols["fell"])), joint_limit_rate=float(np.mean(cols["joint_limit_s"] > 0)),
        plant_impl=d.get("plant_impl", "jax"),
        plant_overflow_rollouts=int(np.sum(cols["plant_overflow"])) if "plant_overflow" in cols else 0,
        plant_diverged_rollouts=int(np.sum(cols["plant_diverged"])) if "plant_diverged" in cols else 0,
        rollouts_per_second=d["size"] / run_s, stop_at_fall=bool(d.get("stop_at_fall", False)),
        simulated_robot_seconds=simulated, robot_seconds_per_wall_second=simulated / run_s, run_s=run_s,
        duration_s=d["duration"], device=recs[-1]["device"], n_devices=recs[-1]["n_devices"],
        jax=last.get("jax"), platform=last.get("platform"), dtype=d["dtype"], chunk_size=store.chunk_size,
        n_chunks=store.n_chunks, compile_s=last.get("compile_s"), wall_s_last_run=last.get("wall_s"),
        code_version=man["code_version"], varied=varied,
        metrics_mean={k: float(np.nanmean(cols[k])) if np.any(np.isfinite(cols[k].astype(float))) else None
                      for k in METRICS},
        joint_limits=joint_limit_breakdown(cols, _base(d)["robot"].joint_names) if "limit_joint" in cols else None,
        fragile=fragile, fragile_table=fragile_markdown(fragile, varied), design=d,
        parameters_doc={k: f"{v.doc} [{v.unit}]" for k, v in PARAMETERS.items()}, metrics_doc=METRICS)
    (store.out / "fragile.md").write_text(summary["fragile_table"] + "\n")
    if plots:
        summary["plots"] = plot_maps(store.out, cols, varied)
    _atomic_json(store.out / "summary.json", summary)
    return summary


def joint_limit_breakdown(cols, joint_names) -> dict:
    """Which joints the rollouts put on a limit of their range: per joint (and limit side), the
    rollouts whose longest time at a limit was that joint's (``longest``, ``longest_standing``:
    among those that did not fall), the rollouts where it was the first to reach a limit
    (``first``), and the mean time the longest-limited joint spent there (``mean_time_s``), most
    frequent first; and ``standing_mean_joint_limit_s``, the mean ``joint_limit_s`` of the
    rollouts that stay up."""
    lj = np.asarray(cols["limit_joint"], int)
    up = np.asarray(cols["limit_joint_upper"], bool)
    fj = np.asarray(cols["first_limit_joint"], int)
    fell = np.asarray(cols["fell"], bool)
    t = np.asarray(cols["limit_joint_time_s"], float)
    rows = {}
    for k in np.unique(np.concatenate([lj[lj >= 0], fj[fj >= 0]])):
        for side, sel_side in (("upper", up), ("lower", ~up)):
            sel = (lj == k) & sel_side
            if sel.any():
                rows[f"{joint_names[k]} ({side})"] = dict(longest=int(sel.sum()), longest_standing=int((sel & ~fell).sum()),
                                                          mean_time_s=float(t[sel].mean()))
        first = int(np.sum(fj == k))
        if first:
            rows.setdefault(f"{joint_names[k]} (first)", {})["first"] = first
    order = sorted(rows, key=lambda r: -max(rows[r].get("longest", 0), rows[r].get("first", 0)))
    standing = ~fell
    jl = np.asarray(cols["joint_limit_s"], float)
    return dict(joints={r: rows[r] for r in order},
                standing_rollouts=int(standing.sum()),
                standing_with_a_joint_at_a_limit=int(np.sum(standing & (jl > 0))),
                standing_mean_joint_limit_s=float(jl[standing].mean()) if standing.any() else None)


def simulated_seconds(d, cols):
    """Simulated time of each rollout (s): the design's duration, or with ``stop_at_fall`` the
    time of the fall for a rollout that fell (its simulation stopped there)."""
    dur = np.full(len(cols["fell"]), float(d["duration"]))
    if not d.get("stop_at_fall"):
        return dur
    return np.where(np.asarray(cols["fell"], bool), np.nan_to_num(cols["fall_time_s"].astype(float), nan=0.0), dur)


def _groups(cols, varied):
    keys = np.stack([cols[k] for k in varied], -1)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    return uniq, inv.reshape(-1)


def fragile_settings(cols, varied, top=10):
    """The settings (combinations of the varied parameters) with the lowest success rate, then
    the largest CoM error."""
    uniq, inv = _groups(cols, varied)
    rows = []
    for g in range(len(uniq)):
        sel = inv == g
        rows.append(dict({k: float(uniq[g, j]) for j, k in enumerate(varied)}, n=int(sel.sum()),
                         success_rate=float(np.mean(cols["success"][sel])),
                         fell_rate=float(np.mean(cols["fell"][sel])),
                         joint_limit_rate=float(np.mean(cols["joint_limit_s"][sel] > 0)),
                         com_rms_error_mm=float(1e3 * np.nanmean(cols["com_rms_error_m"][sel])),
                         min_cop_margin_mm=float(1e3 * np.nanmin(cols["min_cop_margin_m"][sel]))))
    rows.sort(key=lambda r: (r["success_rate"], -r["com_rms_error_mm"] if np.isfinite(r["com_rms_error_mm"]) else 0))
    return rows[:top]


def fragile_markdown(rows, varied):
    head = varied + ["n", "success", "fell", "joint at a limit", "CoM RMS (mm)", "min CoP margin (mm)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join([f"{r[k]:.4g}" for k in varied] + [
            str(r["n"]), f"{r['success_rate']:.2f}", f"{r['fell_rate']:.2f}", f"{r['joint_limit_rate']:.2f}",
            f"{r['com_rms_error_mm']:.3g}",
            f"{r['min_cop_margin_mm']:.3g}"]) + " |")
    return "\n".join(lines)


def _binned(x, nbins=12):
    u = np.unique(x)
    if len(u) <= 24:
        return np.searchsorted(u, x), u
    edges = np.quantile(x, np.linspace(0, 1, nbins + 1))
    b = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, nbins - 1)
    return b, 0.5 * (edges[:-1] + edges[1:])


def plot_maps(out, cols, varied):
    """``success_map.png`` and ``com_error_map.png``: one panel per pair of varied parameters,
    the other parameters averaged over."""
    try:
        from matplotlib.figure import Figure  # no pyplot: the caller's backend is left alone
    except ImportError:
        return {}
    pairs = [(a, b) for i, a in enumerate(varied) for b in varied[i + 1:]][:3] or [(varied[0], varied[0])]
    written = {}
    for name, key, label, cmap in (("success_map", "success", "success rate", "RdYlGn"),
                                   ("com_error_map", "com_rms_error_m", "CoM RMS error (mm)", "viridis")):
        fig = Figure(figsize=(5.2 * len(pairs), 4.3))
        axes = fig.subplots(1, len(pairs), squeeze=False)
        for ax, (a, b) in zip(axes[0], pairs):
            ia, va = _binned(cols[a])
            ib, vb = _binned(cols[b])
            val = cols[key].astype(float) * (1e3 if key != "success" else 1.0)
            S = np.zeros((len(vb), len(va)))
            N = np.zeros_like(S)
            ok = np.isfinite(val)
            np.add.at(S, (ib[ok], ia[ok]), val[ok])
            np.add.at(N, (ib[ok], ia[ok]), 1)
            M = np.where(N > 0, S / np.maximum(N, 1), np.nan)
            im = ax.imshow(M, origin="lower", aspect="auto", cmap=cmap,
                           vmin=0 if key == "success" else None, vmax=1 if key == "success" else None)
            step_a, step_b = max(1, len(va) // 6), max(1, len(vb) // 6)
            ax.set_xticks(range(0, len(va), step_a), [f"{x:.3g}" for x in va[::step_a]])
            ax.set_yticks(range(0, len(vb), step_b), [f"{x:.3g}" for x in vb[::step_b]])
            ax.set(xlabel=a, ylabel=b, title=f"{label}, mean over the others")
            fig.colorbar(im, ax=ax)
        fig.tight_layout()
        path = Path(out) / f"{name}.png"
        fig.savefig(path, dpi=100)
        written[name] = str(path)
    return written


def main(argv=None, prog=None):
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    ap.add_argument("--design", default="default", help="'default' or a design JSON file")
    ap.add_argument("--size", type=int, default=None, help="number of rollouts (default: the design's)")
    ap.add_argument("--out", required=True, help="results folder (resumed if it holds this sweep)")
    ap.add_argument("--duration", type=float, default=None, help="simulated seconds per rollout (design's)")
    ap.add_argument("--robot", default=None, help="icub-models name or generated MJCF (.xml) path")
    ap.add_argument("--chunk", type=int, default=None, help="rollouts per stored chunk (default: auto)")
    ap.add_argument("--micro-batch", type=int, default=None,
                    help="rollouts per vmap on a device (default: 8 on the CPU, the whole shard otherwise)")
    ap.add_argument("--memory-limit", type=float, default=None, help="bytes per device (default: the device's)")
    ap.add_argument("--devices", type=int, default=None, help="use the first K local devices (default: all)")
    ap.add_argument("--fast-compile", action="store_true", help="CPU: XLA backend optimization level 0")
    ap.add_argument("--no-plots", action="store_true", help="write no summary plots (summary.json and the chunks only)")
    ap.add_argument("--baseline-rollouts", type=int, default=0,
                    help="also run the MuJoCo-C Python-loop baseline for this many rollouts (CPU)")
    ap.add_argument("--cpu-rollouts", type=int, default=0, help="also time this many rollouts on the CPU devices")
    ap.add_argument("--plant-impl", choices=("jax", "warp"), default=None,
                    help="the design's plant_impl, overridden (warp: MuJoCo Warp, float32 designs, needs warp-lang)")
    ap.add_argument("--stop-at-fall", action="store_true",
                    help="set the design's stop_at_fall: a rollout stops simulating once it has fallen")
    ap.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() first")
    ap.add_argument("--fail-after", type=int, default=None, help=argparse.SUPPRESS)  # tests of the resume
    ap.add_argument("--pause-after-chunk", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    design = load_design(args.design)
    if args.plant_impl is not None:
        design = {k: v for k, v in design.items() if k != "plant_impl"}
        if args.plant_impl != "jax":
            design["plant_impl"] = args.plant_impl
    if args.stop_at_fall:
        design = dict(design, stop_at_fall=True)
    try:
        d0 = normalize_design(design, size=args.size, duration=args.duration, robot=args.robot)
    except _errors().WbcError as e:
        raise SystemExit(f"error: {e}") from e
    import jax

    if d0["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    if args.distributed:
        jax.distributed.initialize()
    devs = jax.local_devices()[: args.devices] if args.devices else None
    try:
        return run_sweep(design, args.size, args.out, duration=args.duration, robot=args.robot, chunk=args.chunk,
                         micro_batch=args.micro_batch, memory_limit=args.memory_limit, devices=devs,
                         fast_compile=args.fast_compile, plots=not args.no_plots, fail_after=args.fail_after,
                         baseline_rollouts=args.baseline_rollouts, cpu_rollouts=args.cpu_rollouts,
                         pause_after_chunk=args.pause_after_chunk)
    except _errors().WbcError as e:
        raise SystemExit(f"error: {e}") from e


if __name__ == "__main__":
    main()
