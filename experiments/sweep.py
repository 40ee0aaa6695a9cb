"""Batched closed-loop sweeps of the balancing experiments: thousands of robots over a
declarative design, resumable. The engine (design axes, chunked storage, devices, resume) is
the library's :mod:`wbc_jax.sim.sweep`; this module adds the experiments' design fields, the
rollout (:mod:`experiments.sweep_loop`), the summary, the maps and the command line.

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
     "knee_bend": 0.0,                   # rad: start and hold a crouch from the home posture (< 0: stretch)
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
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from wbc_jax.sim.sweep import (FORMAT_VERSION, ChunkRunner, InjectedFailure, Store, atomic_json,  # noqa: F401
                               atomic_write_bytes, check_recycling, check_value, design_hash, device_memory_limit, expand_table,
                               normalize_axes, npz_bytes, open_store, run_chunks)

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
               "solver_ls_iterations", "plant_contacts", "knee_bend", "plant_impl", "stop_at_fall", "controller"}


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


def _check_value(name, v):
    from experiments.sweep_loop import PARAMETERS

    check_value(PARAMETERS, name, v)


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
    if isinstance(bend, bool) or not isinstance(bend, (int, float)) or not np.isfinite(bend):
        raise E.DesignError(f"knee_bend {bend!r}: an angle in rad, a crouch from the home posture (negative: "
                            "stretched towards straight legs; 0: none)")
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
    ctrl = design.get("controller", "analytic")
    if ctrl not in ("analytic", "qp"):
        raise E.DesignError(f"controller {ctrl!r}: 'analytic' (eq. 16 + the prioritized TSID) or 'qp' (the "
                            "inequality-constrained QP-TSID)")
    if ctrl != "analytic":  # (absent for "analytic": the designs written before it keep their hash)
        if d["experiment"] != "double_support":
            raise E.DesignError(f"controller {ctrl!r} is for double_support; {d['experiment']} runs the analytic "
                                "controller")
        d["controller"] = ctrl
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
    axes, fx, replicates = normalize_axes(design.get("parameters", {}), design.get("fixed", {}), d["kind"], d["size"],
                                          PARAMETERS)
    if d["kind"] == "grid":
        d["replicates"] = replicates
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


def expand_design(d: dict) -> dict:
    """The table of a normalized design: ``{name: (n,) float64}`` for every parameter, plus
    ``index`` (n,) int64 (:func:`wbc_jax.sim.sweep.expand_table`)."""
    from experiments.sweep_loop import parameters_for

    return expand_table(d, parameters_for(d["robot"]))


# --- execution ---------------------------------------------------------------------------------------


_CACHE = {}


def check_knee_bend(d):
    """``DesignError`` before anything is written when the design's ``knee_bend`` does not fit
    its robot (a leg joint pushed out of its range, no ``[crouch]`` in its description)."""
    from experiments.double_support import check_knee_bend_fits
    from wbc_jax.errors import DesignError, ModelError

    try:
        check_knee_bend_fits(d["robot"], d.get("knee_bend", 0.0))
    except ModelError as e:
        raise DesignError(f"knee_bend {d['knee_bend']}: {e}") from None


def _base(d):
    from experiments.sweep_loop import BaseSpec, make_base

    spec = BaseSpec(experiment=d["experiment"], robot=d["robot"], duration=d["duration"], actuation=d["actuation"],
                    dtype=d["dtype"], true_motor_seed=d["true_motor_seed"], true_motor_spread=d["true_motor_spread"],
                    settle=d["settle"], solver_iterations=d["solver_iterations"],
                    solver_ls_iterations=d["solver_ls_iterations"], plant_contacts=d.get("plant_contacts", "all"),
                    knee_bend=d.get("knee_bend", 0.0), plant_impl=d.get("plant_impl", "jax"),
                    stop_at_fall=d.get("stop_at_fall", False), controller=d.get("controller", "analytic"))
    key = ("base", spec)
    if key not in _CACHE:
        _CACHE[key] = make_base(spec)
    return _CACHE[key]


class Runner(ChunkRunner):
    """The balancing experiments' chunk runner: one rollout is
    :func:`experiments.sweep_loop.rollout_metrics` of the design's base experiment."""

    def __init__(self, d, devices, micro_batch=None, memory_limit=None, fast_compile=False, log=print, slots=None,
                 swap_every=1):
        from experiments.sweep_loop import PARAMETERS

        devices = list(devices)
        # MuJoCo Warp on several host CPU devices at once stalls when one call holds more than
        # one world (its CPU kernels run inside the FFI callback): one rollout per vmap there
        one_world = d.get("plant_impl", "jax") == "warp" and devices[0].platform == "cpu" and len(devices) > 1
        if one_world and (micro_batch or 1) > 1:
            raise _errors().DesignError(f"--micro-batch {micro_batch}: the warp plant on {len(devices)} CPU devices "
                                        "takes one rollout per vmap (--micro-batch 1), or run it on one device "
                                        "(--devices 1)")
        if one_world and (slots or 1) > 1:
            raise _errors().DesignError(f"--slots {slots}: the warp plant on {len(devices)} CPU devices takes one "
                                        "rollout per vmap (--slots 1), or run it on one device (--devices 1)")
        super().__init__(d, devices, tuple(PARAMETERS), micro_batch, memory_limit, fast_compile, log, one_world,
                         slots=slots, swap_every=swap_every)

    def _base_for(self, micro, local_n):
        from wbc_jax.sim import plant_for_worlds

        base = _base(self.d)
        # a warp plant's contact pool is shared by the worlds of one vmapped call
        return dict(base, plant=plant_for_worlds(base["plant"], min(micro, local_n)))

    def rollout_inputs(self, slots, local_n):
        import jax

        from experiments.sweep_loop import rollout_kwargs

        base = self._base_for(slots, local_n)
        seed = self.d["seed"]
        return lambda p, i: rollout_kwargs(base, p, jax.random.fold_in(jax.random.PRNGKey(seed), i))

    def rollout_fn(self, micro, local_n):
        import jax

        from experiments.sweep_loop import rollout_metrics

        base = self._base_for(micro, local_n)
        seed = self.d["seed"]
        return lambda p, i: rollout_metrics(base, p, jax.random.fold_in(jax.random.PRNGKey(seed), i))


def run_sweep(design="default", size=None, out="results/sweep", *, duration=None, robot=None, chunk=None,
              micro_batch=None, memory_limit=None, devices=None, fast_compile=False, plots=True, fail_after=None,
              baseline_rollouts=0, cpu_rollouts=0, quiet=False, pause_after_chunk=0.0, slots=None,
              swap_every=1) -> dict:
    """Run (or resume) a sweep; returns the summary (also written to ``out/summary.json``).
    ``slots``: recycled rollout slots per device (:class:`wbc_jax.sim.sweep.ChunkRunner`)
    instead of micro-batches; the results do not depend on it."""
    raw = load_design(design)
    d = normalize_design(raw, size=size, duration=duration, robot=robot)
    table = expand_design(d)
    raw = dict(raw, size=d["size"], duration=d["duration"], robot=d["robot"])
    check_knee_bend(d)
    check_recycling(slots, swap_every, micro_batch)  # (before anything is written; the runner comes later)
    if d.get("plant_impl", "jax") == "warp":
        from wbc_jax.sim import warp_unavailable

        if warp_unavailable():
            raise _errors().DesignError(f"plant_impl 'warp': {warp_unavailable()}")
    import jax

    if d["dtype"] == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    log = (lambda *a, **k: None) if quiet else (lambda *a, **k: print(*a, **k, flush=True))  # noqa: E731
    done = run_chunks(d, table, out, lambda devs: Runner(d, devs, micro_batch, memory_limit, fast_compile, log, slots,
                                                                 swap_every),
                      chunk=chunk, devices=devices, log=log, quiet=quiet, fail_after=fail_after,
                      pause_after_chunk=pause_after_chunk)
    if done is None:  # not process 0
        return {}
    store, man, _ = done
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
        atomic_json(store.out / "summary.json", summary)
    log(json.dumps({k: v for k, v in summary.items() if k in SHOWN}, indent=1))
    log(summary["fragile_table"])
    return summary


SHOWN = ("n_rollouts", "controller", "qp_solved_fraction", "success_rate", "fell_rate", "joint_limit_rate", "joint_limits", "plant_diverged_rollouts",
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
    atomic_write_bytes(store.out / "results.npz", npz_bytes(cols))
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
        controller=d.get("controller", "analytic"), qp_solved_fraction=qp_solved_overall(d, cols),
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
    atomic_json(store.out / "summary.json", summary)
    return summary


COMPARED_METRICS = ("com_rms_error_m", "min_cop_margin_m", "max_friction_cone_violation_N", "min_normal_force_N",
                    "torque_tracking_rms_Nm", "posture_rms_error_rad", "joint_limit_s", "tsid_ok_fraction")


def compare_sweeps(a, b, control_dt=0.01) -> dict:
    """How the results of two finished sweep folders of the same design differ, rollout by
    rollout (the same rollouts run another way, e.g. with and without recycled slots): rows
    whose outcome (``fell``, ``success``) differs, the largest difference of the fall times, how
    many of them exceed one control period, and the largest relative difference of each metric
    of :data:`COMPARED_METRICS` over the rollouts that stood in both."""
    ca, cb = (_results_of(f) for f in (a, b))
    if not np.array_equal(ca["index"], cb["index"]):
        raise _errors().ResultsFolderError(f"{a} and {b} hold other rollouts: not the same sweep")
    fell_a, fell_b = (np.asarray(c["fell"], bool) for c in (ca, cb))
    same = (fell_a == fell_b) & (np.asarray(ca["success"], bool) == np.asarray(cb["success"], bool))
    both = fell_a & fell_b
    dt_fall = np.abs(ca["fall_time_s"][both].astype(float) - cb["fall_time_s"][both].astype(float))
    stood = ~fell_a & ~fell_b
    rel = {}
    for k in COMPARED_METRICS:
        x, y = ca[k][stood].astype(float), cb[k][stood].astype(float)
        scale = np.maximum(np.maximum(np.abs(x), np.abs(y)), 1e-12)
        rel[k] = float(np.max(np.abs(x - y) / scale)) if stood.any() else None
    return dict(n_rollouts=int(len(same)), outcome_differs=int(np.sum(~same)), fell_both=int(both.sum()),
                stood_both=int(stood.sum()), fall_time_max_diff_s=float(dt_fall.max()) if both.any() else 0.0,
                fall_time_beyond_one_period=int(np.sum(dt_fall > control_dt * (1 + 1e-6))), control_dt=control_dt,
                standing_metric_max_rel_diff=rel)


def _results_of(folder):
    path = Path(folder) / "results.npz"
    if not path.is_file():
        raise _errors().ResultsFolderError(f"{folder}: no results.npz (not a finished sweep)")
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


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


def qp_solved_overall(d, cols):
    """The fraction of all the sweep's control steps whose QP reached the solver's tolerance
    (each rollout's ``qp_solved_fraction`` weighted by its simulated time); ``None`` without
    the QP controller."""
    if "qp_solved_fraction" not in cols or d.get("controller", "analytic") != "qp":
        return None
    w = simulated_seconds(d, cols)
    f = np.asarray(cols["qp_solved_fraction"], float)
    return float(np.sum(w * f) / np.sum(w)) if np.sum(w) > 0 else None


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
    ap.add_argument("--slots", type=int, default=None,
                    help="recycled rollout slots per device instead of micro-batches: a slot whose rollout ended "
                         "(its duration, or its fall with --stop-at-fall) takes the chunk's next rollout; the "
                         "results are the same (default: off)")
    ap.add_argument("--swap-every", type=int, default=1,
                    help="with --slots: control periods between slot swaps (default 1)")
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
    ap.add_argument("--distributed", action="store_true",
                    help="call jax.distributed.initialize() first (under SLURM and other clusters it finds the "
                         "processes itself; elsewhere give --coordinator, --num-processes and --process-id)")
    ap.add_argument("--coordinator", default=None, help="with --distributed: HOST:PORT of process 0")
    ap.add_argument("--num-processes", type=int, default=None, help="with --distributed: the number of processes")
    ap.add_argument("--process-id", type=int, default=None, help="with --distributed: this process's id (0 .. P-1)")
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
    given = [x is not None for x in (args.coordinator, args.num_processes, args.process_id)]
    if any(given) and not (args.distributed and all(given)):
        ap.error("--coordinator, --num-processes and --process-id go together, with --distributed")
    if args.distributed:
        if jax.config.jax_platforms in ("cpu",) or os.environ.get("JAX_PLATFORMS") == "cpu":
            jax.config.update("jax_cpu_collectives_implementation", "gloo")  # the barriers between CPU processes
        kw = {}
        if all(given):
            if not 0 <= args.process_id < args.num_processes:
                ap.error(f"--process-id {args.process_id}: 0 .. {args.num_processes - 1}")
            kw = dict(coordinator_address=args.coordinator, num_processes=args.num_processes,
                      process_id=args.process_id)
        jax.distributed.initialize(**kw)
    devs = jax.local_devices()[: args.devices] if args.devices else None
    try:
        return run_sweep(design, args.size, args.out, duration=args.duration, robot=args.robot, chunk=args.chunk,
                         micro_batch=args.micro_batch, memory_limit=args.memory_limit, devices=devs,
                         fast_compile=args.fast_compile, plots=not args.no_plots, fail_after=args.fail_after,
                         baseline_rollouts=args.baseline_rollouts, cpu_rollouts=args.cpu_rollouts,
                         pause_after_chunk=args.pause_after_chunk, slots=args.slots, swap_every=args.swap_every)
    except _errors().WbcError as e:
        raise SystemExit(f"error: {e}") from e


if __name__ == "__main__":
    main()
