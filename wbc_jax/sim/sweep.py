"""The batched sweep engine: many closed-loop rollouts over a declarative design, in resumable
chunks, spread over the local devices (and hosts).

A *design* varies some parameters of a rollout and fixes others; this module holds what does
not depend on what the rollout is:

* the parameter table (:class:`Parameter`: default, unit, doc, valid range) and the design's
  axes: grid axes (a list of values, ``{"linspace": [lo, hi]}``, ``{"logspace": [lo, hi]}``,
  optionally with ``"num"``; axes without a count share the size, spread as evenly as its prime
  factors allow) or random ones (``{"uniform" | "loguniform" | "normal": [a, b]}``,
  ``{"choice": [values]}``), fixed values (a number or ``{"like": NAME, "scale": s}``);
  :func:`normalize_axes`, :func:`expand_table` (one row per rollout, every parameter filled);
* the results folder (:class:`Store`, :func:`open_store`): ``manifest.json`` (the design, its
  hash, the code version, one record per run and per chunk) and ``chunks/chunk_NNNNNN.npz``
  (columnar) with a JSON record beside each (rows, sha256 of the ``.npz``), both written
  atomically; a chunk counts as finished only when both exist and agree, so a sweep killed at
  any point resumes with the chunks it had finished; a folder of another design is refused
  before anything is written;
* the execution (:class:`ChunkRunner`, :func:`run_chunks`): a chunk is padded to a multiple of
  the local device count and spread over the devices with ``jax.shard_map`` (batch axis
  ``"batch"``); on each device its rows run as ``lax.map`` over ``vmap``-ed micro-batches,
  sized to the device memory (the compiled function's ``memory_analysis()`` must fit in 80 %
  of the device's ``bytes_limit``; if not, or on an out-of-memory error at run time, the
  micro-batch is halved and the chunk recomputed). Several processes
  (``jax.distributed.initialize()``) share one results folder: process ``p`` of ``P`` computes
  the chunks ``i % P == p``, and process 0 writes the manifest.

What a rollout is (its parameters, its metrics, the robot and the plant) is the caller's: a
:class:`ChunkRunner` subclass gives the traced ``fn(p, i)`` of one rollout. The balancing
experiments' sweeps (``experiments/sweep.py``, ``wbc-jax sweep``) are one such caller.
"""

from __future__ import annotations

import abc
import hashlib
import io
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from wbc_jax._jsonfile import write_bytes_atomic, write_report
from wbc_jax.errors import DesignError, ResultsFolderError, UnknownNameError

FORMAT_VERSION = 1

_CACHE = {}


class Parameter(NamedTuple):
    """One parameter a design can vary or fix."""

    default: object  # a number, or the name of another parameter whose value it takes
    unit: str
    doc: str
    low: float = -np.inf  # valid range (inclusive unless strict)
    high: float = np.inf
    strict_low: bool = False
    needs: str = ""  # what the parameter acts through (the caller's check), e.g. "motor"


# --- designs --------------------------------------------------------------------------------------


def check_value(parameters: dict, name: str, v):
    """``DesignError`` naming ``name`` unless every value in ``v`` is finite and in its range."""
    spec = parameters[name]
    arr = np.asarray(v, np.float64)
    if not np.all(np.isfinite(arr)):
        raise DesignError(f"parameter {name!r}: non-finite value(s) {v!r}")
    lo_bad = arr <= spec.low if spec.strict_low else arr < spec.low
    if np.any(lo_bad) or np.any(arr > spec.high):
        op = ">" if spec.strict_low else ">="
        raise DesignError(f"parameter {name!r} ({spec.doc}): values must be {op} {spec.low} and <= {spec.high}, "
                          f"got {arr.min():g} .. {arr.max():g}")




def factor_counts(total: int, n_axes: int) -> list:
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


def _normalize_spec(name, spec, kind, parameters):
    if kind == "grid":
        if isinstance(spec, (list, tuple)):
            if len(spec) == 0:
                raise DesignError(f"parameter {name!r}: empty list of values")
            check_value(parameters, name, spec)
            return {"values": [float(x) for x in spec], "num": len(spec)}
        if isinstance(spec, dict) and len(set(spec) & {"linspace", "logspace"}) == 1 and \
                not set(spec) - {"linspace", "logspace", "num"}:
            rule = "linspace" if "linspace" in spec else "logspace"
            lo_hi = spec[rule]
            if not (isinstance(lo_hi, (list, tuple)) and len(lo_hi) == 2):
                raise DesignError(f"parameter {name!r}: {rule} needs [low, high], got {lo_hi!r}")
            lo, hi = (float(x) for x in lo_hi)
            if rule == "logspace" and not (lo > 0 and hi > 0):
                raise DesignError(f"parameter {name!r}: logspace bounds must be > 0, got {lo_hi!r}")
            out = {rule: [lo, hi]}
            if "num" in spec:
                if int(spec["num"]) < 1:
                    raise DesignError(f"parameter {name!r}: num must be >= 1, got {spec['num']!r}")
                out["num"] = int(spec["num"])
            return out
        raise DesignError(f"parameter {name!r}: a grid axis is a list of values, {{'linspace': [lo, hi]}} or "
                            f"{{'logspace': [lo, hi]}} (optionally with 'num'), got {spec!r}")
    if isinstance(spec, dict) and len(spec) == 1:
        (rule, arg), = spec.items()
        if rule in ("uniform", "loguniform", "normal") and isinstance(arg, (list, tuple)) and len(arg) == 2:
            a, b = float(arg[0]), float(arg[1])
            if rule == "loguniform" and not (a > 0 and b > 0):
                raise DesignError(f"parameter {name!r}: loguniform bounds must be > 0, got {arg!r}")
            if rule in ("uniform", "loguniform"):
                check_value(parameters, name, [a, b])
            return {rule: [a, b]}
        if rule == "choice" and isinstance(arg, (list, tuple)):
            if not arg:
                raise DesignError(f"parameter {name!r}: empty choice list")
            check_value(parameters, name, arg)
            return {"choice": [float(x) for x in arg]}
    raise DesignError(f"parameter {name!r}: a random axis is {{'uniform'|'loguniform'|'normal': [a, b]}} or "
                        f"{{'choice': [values]}}, got {spec!r}")


def grid_values(a):
    if "values" in a:
        return a["values"]
    if "linspace" in a:
        return np.linspace(*a["linspace"], a["num"]).tolist()
    return np.geomspace(*a["logspace"], a["num"]).tolist()


def normalize_axes(params, fixed, kind: str, size: int, parameters: dict):
    """``(axes, fixed, replicates)``: the checked, canonical varied axes (grid axes with their
    ``num`` and ``values``), fixed values and the number of grid repetitions (1 for random
    designs) of a design's ``parameters`` and ``fixed`` entries, for ``size`` rollouts.
    ``UnknownNameError`` / ``DesignError`` name the culprit."""
    fixed = fixed or {}
    if not isinstance(params, dict) or not params:
        raise DesignError("the design varies no parameter: 'parameters' is empty or missing")
    for name in list(params) + list(fixed):
        if name not in parameters:
            raise UnknownNameError("sweep parameter", name, parameters)
    both = set(params) & set(fixed)
    if both:
        raise DesignError(f"parameter(s) {sorted(both)} are both varied and fixed")
    axes = {name: _normalize_spec(name, spec, kind, parameters) for name, spec in params.items()}
    fx = {}
    for name, v in fixed.items():
        if isinstance(v, dict):
            if set(v) - {"like", "scale"} or "like" not in v or v["like"] not in parameters:
                raise DesignError(f"fixed {name!r}: a number or {{'like': PARAMETER, 'scale': s}}, got {v!r}")
            fx[name] = {"like": v["like"], "scale": float(v.get("scale", 1.0))}
        else:
            check_value(parameters, name, v)
            fx[name] = float(v)
    replicates = 1
    if kind == "grid":
        free = [n for n, a in axes.items() if "num" not in a]
        known = int(np.prod([a["num"] for a in axes.values() if "num" in a])) if len(free) < len(axes) else 1
        if free:
            if size % known:
                raise DesignError(f"size {size} is not a multiple of the axes with a count ({known})")
            for n, c in zip(free, factor_counts(size // known, len(free))):
                axes[n]["num"] = c
        else:
            if size % known:
                raise DesignError(f"size {size} is not a multiple of the grid's {known} points "
                                  f"({' x '.join(str(a['num']) for a in axes.values())})")
            replicates = size // known
        for n, a in axes.items():
            a["values"] = grid_values(a)
            check_value(parameters, n, a["values"])
    return axes, fx, replicates


def expand_table(d: dict, parameters: dict) -> dict:
    """The table of a normalized design (``size``, ``kind``, ``seed``, ``parameters`` (the
    axes), ``fixed``, ``replicates``): ``{name: (n,) float64}`` for every parameter of
    ``parameters`` (the unvaried ones at their default, or like another), plus ``index`` (n,)
    int64. Row ``i`` does not depend on the chunking."""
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
                check_value(parameters, k, v)
    for k, v in d["fixed"].items():
        if not isinstance(v, dict):
            cols[k] = np.full(n, v)
    unresolved = [k for k in parameters if k not in cols]
    for _ in range(len(parameters)):
        for k in list(unresolved):
            spec = d["fixed"].get(k)
            src, scale = (spec["like"], spec["scale"]) if isinstance(spec, dict) else (parameters[k].default, 1.0)
            if isinstance(src, str):
                if src in cols:
                    cols[k] = scale * cols[src]
                    unresolved.remove(k)
            else:
                cols[k] = np.full(n, float(src))
                unresolved.remove(k)
    if unresolved:
        raise DesignError(f"circular 'like' references among {unresolved}")
    for k in parameters:
        check_value(parameters, k, cols[k])
    out = {k: np.asarray(cols[k], np.float64) for k in parameters}
    out["index"] = np.arange(n, dtype=np.int64)
    return out


def design_hash(d: dict) -> str:
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


# --- storage ---------------------------------------------------------------------------------------


def atomic_write_bytes(path: Path, data: bytes):
    """Write ``data`` to ``path`` atomically (a temporary file renamed over it)."""
    write_bytes_atomic(path, data)


def atomic_json(path: Path, obj):
    """Write ``obj`` as JSON to ``path`` atomically."""
    write_report(path, obj, indent=1)


def npz_bytes(cols: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **cols)
    return buf.getvalue()


def code_version(root=None) -> dict:
    """``{"commit", "dirty"}`` of the git checkout at ``root`` (default: the one holding this
    package; ``None`` values outside a checkout)."""
    root = Path(__file__).resolve().parents[2] if root is None else Path(root)
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip() or None
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                    capture_output=True, text=True, timeout=10).stdout.strip()) if commit else None
    except (OSError, subprocess.SubprocessError):
        commit, dirty = None, None
    return {"commit": commit, "dirty": dirty}


class Store:
    """The results folder of one sweep (module doc): the manifest and the chunks."""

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
        data = npz_bytes(cols)
        atomic_write_bytes(npz, data)
        record = dict(record, chunk=i, rows=list(self.chunk_rows(i)), sha256=hashlib.sha256(data).hexdigest())
        atomic_json(rec, record)
        return record

    def read_chunk(self, i):
        with np.load(self.paths(i)[0]) as z:
            return {k: z[k] for k in z.files}

    def record(self, i):
        return json.loads(self.paths(i)[1].read_text())


def open_store(out, d, chunk, n_local_devices, platform, is_writer=True):
    """Create or reopen the results folder of the normalized design ``d``; refuse one of
    another sweep (nothing written)."""
    out = Path(out)
    mpath = out / "manifest.json"
    h = design_hash(d)
    if mpath.is_file():
        try:
            man = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise ResultsFolderError(f"{mpath}: not a readable manifest ({e}); not touching this folder") from e
        if man.get("format_version") != FORMAT_VERSION or man.get("design_hash") != h:
            old = man.get("design", {})
            diff = sorted(k for k in set(old) | set(d) if old.get(k) != d.get(k))
            raise ResultsFolderError(f"{out} holds another sweep (design fields that differ: {diff}); "
                                       f"use another --out or remove it; nothing was written")
        if chunk is not None and chunk != man["chunk_size"]:
            raise ResultsFolderError(f"{out}: the sweep was started with --chunk {man['chunk_size']}, not {chunk}; "
                                       f"resume without --chunk or with the same value")
        return Store(out, d, man["n_chunks"], man["chunk_size"]), man
    # a folder holding only the command line's run record (wbc-jax sweep writes it first) is new
    if out.exists() and any(p.name != "run.json" for p in out.iterdir()):
        raise ResultsFolderError(f"{out} exists, is not empty and has no manifest.json: not a sweep folder; "
                                   f"nothing was written")
    if chunk is None:
        chunk = default_chunk(d["size"], n_local_devices, platform)
    if chunk < 1:
        raise DesignError(f"--chunk must be >= 1, got {chunk}")
    n_chunks = math.ceil(d["size"] / chunk)
    man = dict(format_version=FORMAT_VERSION, design=d, design_hash=h, n_rollouts=d["size"], chunk_size=chunk,
               n_chunks=n_chunks, code_version=code_version(), created_at=time.time(), runs=[], chunks={})
    if is_writer:
        out.mkdir(parents=True, exist_ok=True)
        atomic_json(mpath, man)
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


# --- execution -------------------------------------------------------------------------------------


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


def check_recycling(slots, swap_every, micro_batch):
    """``DesignError`` naming the culprit unless ``slots`` (``None``: no recycling) and
    ``swap_every`` are integers >= 1 and the slots do not come with a micro-batch."""
    for name, v in (("slots", slots), ("swap_every", swap_every)):
        if v is not None and (isinstance(v, bool) or int(v) != v or v < 1):
            raise DesignError(f"{name} must be an integer >= 1, got {v!r}")
    if slots is not None and micro_batch is not None:
        raise DesignError("give --slots or --micro-batch, not both (the slots take the micro-batch's place)")


class ChunkRunner(abc.ABC):
    """Compiles and runs chunks of one design on a set of local devices.

    Subclasses (or callers) provide :meth:`rollout_fn`: ``rollout_fn(micro, local_n)`` ->
    ``fn(p, i)``, the traced metrics (dict of scalars) of one rollout from its parameter row
    ``p`` (dict of scalars) and its index ``i`` in the design; ``parameters`` names the
    design table's parameter columns. ``one_world``: one rollout per ``vmap`` (plants that
    cannot batch on this platform).

    With ``slots`` (an int), the rows of a device run through that many recycled rollout
    slots (:func:`wbc_jax.sim.recycle.recycled_rollouts`: a slot whose rollout has ended takes
    the next row at once) instead of micro-batches; the subclass then also provides
    :meth:`rollout_inputs`: ``rollout_inputs(slots, local_n)`` -> ``make(p, i)``, the keyword
    arguments of :func:`wbc_jax.sim.rollout` (a reducer included) of one rollout. The slot
    count takes the micro-batch's place everywhere (memory sizing, splitting, records)."""

    def __init__(self, d, devices, parameters, micro_batch=None, memory_limit=None, fast_compile=False, log=print,
                 one_world=False, slots=None, swap_every=1):
        from jax.sharding import Mesh

        self.d, self.devices = d, list(devices)
        self.parameters = tuple(parameters)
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
        self.one_world = bool(one_world)
        check_recycling(slots, swap_every, micro_batch)
        self.recycle = slots is not None
        if self.recycle and self.rollout_inputs is None:
            raise DesignError(f"{type(self).__name__} has no rollout_inputs: it cannot recycle rollout slots")
        if self.recycle:
            self.micro = int(slots)
        self.swap_every = int(swap_every)

    @abc.abstractmethod
    def rollout_fn(self, micro, local_n):
        """``fn(p, i)``: the traced metrics of one rollout (see the class doc)."""

    # ``rollout_inputs(slots, local_n)`` -> ``make(p, i)``, the :func:`wbc_jax.sim.rollout`
    # arguments of one rollout: a method of the subclasses that can recycle slots (class doc)
    rollout_inputs = None

    def _local_fn(self, micro, local_n):
        import jax

        if self.recycle:
            from wbc_jax.sim.recycle import recycled_rollouts

            make = self.rollout_inputs(micro, local_n)
            return lambda P, idx: recycled_rollouts(make, P, idx, slots=micro, swap_every=self.swap_every)
        fn = self.rollout_fn(micro, local_n)

        def one(a):
            p, i = a
            return fn(p, i)

        def local(P, idx):
            if micro >= local_n:
                return jax.vmap(lambda p, i: one((p, i)))(P, idx)
            return jax.lax.map(one, (P, idx), batch_size=micro)

        return local

    def compiled(self, micro, local_n):
        """The compiled chunk function for ``local_n`` rows per device in micro-batches."""
        import jax
        from jax.sharding import NamedSharding, PartitionSpec as PS

        key = ("fn", type(self).__qualname__, design_hash(self.d), tuple(str(x) for x in self.devices), micro, local_n,
               self.fast_compile, self.recycle, self.swap_every)
        if key in _CACHE:
            return _CACHE[key]

        dt = np.float64 if self.d["dtype"] == "float64" else np.float32
        n = local_n * self.n_dev
        sh = NamedSharding(self.mesh, PS("batch"))
        fn = jax.jit(jax.shard_map(self._local_fn(micro, local_n), mesh=self.mesh, in_specs=(PS("batch"), PS("batch")),
                                   out_specs=PS("batch"), check_vma=False), in_shardings=(sh, sh), out_shardings=sh)
        args = ({k: jax.ShapeDtypeStruct((n,), dt, sharding=sh) for k in self.parameters},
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
        unit = f"{micro} recycled slot(s)" if self.recycle else f"micro-batch {micro}"
        self.log(f"compiled {n} rollouts ({self.n_dev} device(s) x {local_n}, {unit}) in {dt_c:.1f} s; "
                 f"memory per device {mem / 2 ** 20 if mem else float('nan'):.1f} MiB of "
                 f"{self.memory_limit / 2 ** 20:.0f} MiB")
        _CACHE[key] = (c, sh, mem)
        return _CACHE[key]

    def _rows_per_device(self, rows, micro):
        """Rows a device runs (padded to whole micro-batches, unless the slots are recycled)."""
        local_n = math.ceil(rows / self.n_dev)
        return local_n if self.recycle else math.ceil(local_n / micro) * micro

    def _plan(self, rows):
        local_n = math.ceil(rows / self.n_dev)
        micro = self.micro or (1 if self.one_world else 8 if self.platform == "cpu" else local_n)
        micro = max(1, min(micro, local_n))
        if not self.recycle:
            local_n = math.ceil(local_n / micro) * micro
        return micro, local_n

    def run_chunk(self, table, lo, hi):
        """Metrics (host NumPy columns) of rows ``lo:hi`` of the design table."""
        import jax

        rows = hi - lo
        micro, local_n = self._plan(rows)
        while True:
            c, sh, mem = self.compiled(micro, local_n)
            if mem is not None and mem > 0.8 * self.memory_limit and micro > 1:
                self.splits.append(dict(micro=micro, bytes=mem, limit=self.memory_limit))
                self.log(f"micro-batch {micro} needs {mem / 2 ** 20:.1f} MiB per device > 80 % of "
                         f"{self.memory_limit / 2 ** 20:.1f} MiB: splitting")
                micro = max(1, micro // 2)
                local_n = self._rows_per_device(rows, micro)
                self.micro = micro
                continue
            n = local_n * self.n_dev
            pad = np.minimum(np.arange(lo, lo + n), hi - 1)  # padding repeats the last row
            dt = np.float64 if self.d["dtype"] == "float64" else np.float32
            P = {k: jax.device_put(table[k][pad].astype(dt), sh) for k in self.parameters}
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
                    local_n = self._rows_per_device(rows, micro)
                    self.micro = micro
                    continue
                raise
            res = {k: np.asarray(v)[:rows] for k, v in out.items()}
            info = dict(micro_batch=micro, rows_per_device=local_n, padded=n - rows)
            if self.recycle:
                info.update(recycled_slots=micro, swap_every=self.swap_every)
            return res, run_s, info


def progress_bar(done, total, rollouts, rate, eta, width=30):
    fill = int(width * done / max(total, 1))
    bar = "#" * fill + "." * (width - fill)
    sys.stdout.write(f"\r[{bar}] {done}/{total} chunks  {rollouts} rollouts  {rate:8.2f} rollouts/s  "
                     f"ETA {eta:7.0f} s")
    sys.stdout.flush()
    if done == total:
        sys.stdout.write("\n")


class InjectedFailure(RuntimeError):
    """Raised by :func:`run_chunks` with ``fail_after=k`` after ``k`` chunks (tests of the resume)."""


def run_chunks(d: dict, table: dict, out, make_runner, *, chunk=None, devices=None, log=print, quiet=False,
               fail_after=None, pause_after_chunk=0.0):
    """Run (or resume) the chunks of the normalized design ``d`` (its ``table`` of
    :func:`expand_table`) into the results folder ``out``; ``make_runner(devices)`` -> the
    :class:`ChunkRunner`, built when the first chunk is to run. Returns ``(store, manifest,
    run_record)`` on process 0 (after every process has finished), ``None`` on the others."""
    import jax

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
        atomic_json(store.manifest_path, man)
    log(f"sweep {d['name']!r}: {d['size']} rollouts of {d['duration']} s in {store.n_chunks} chunks of "
        f"{store.chunk_size}; {store.n_chunks - len(todo)} already finished, {len(todo)} to run on "
        f"{len(devs)} x {devs[0].device_kind}")
    runner = None
    t_start = time.perf_counter()
    done_rollouts, run_total = 0, 0.0
    for n_done, i in enumerate(todo):
        if runner is None:
            runner = make_runner(devs)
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
            atomic_json(store.manifest_path, man)
        if not quiet:
            rate = done_rollouts / max(run_total, 1e-9)
            left = sum(min(store.chunk_size, d["size"] - j * store.chunk_size) for j in todo[n_done + 1:])
            progress_bar(store.n_chunks - len(todo) + n_done + 1, store.n_chunks, done_rollouts, rate, left / rate)
        if pause_after_chunk:
            time.sleep(pause_after_chunk)
        if fail_after is not None and n_done + 1 >= fail_after:
            raise InjectedFailure(f"injected failure after {n_done + 1} chunk(s)")
    if nproc > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("wbc_jax sweep: all chunks written")
    if pid != 0:
        return None
    missing = [i for i in range(store.n_chunks) if not store.finished(i)]
    if missing:
        raise ResultsFolderError(f"{store.out}: chunks {missing[:10]} are missing after the run")
    for i in range(store.n_chunks):  # records of other processes
        if str(i) not in man["chunks"]:
            r = store.record(i)
            man["chunks"][str(i)] = {k: r[k] for k in ("finished_at", "run", "process", "run_s", "n_rollouts")}
    run_rec["finished_at"] = time.time()
    run_rec["wall_s"] = time.perf_counter() - t_start
    atomic_json(store.manifest_path, man)
    return store, man, run_rec
