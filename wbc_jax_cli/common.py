"""What the command groups of ``wbc-jax`` share: the one-line error and its exit codes, the
parser class, the help epilog, the shared options, the checks done before anything heavy is
imported, the device and precision, the output folder or file, the run record
(:mod:`wbc_jax.runinfo`) and the call of a module's own ``main``.

Each command group (:mod:`wbc_jax_cli.models`, ``run``, ``sweep``, ``identify``, ``bench``,
``render``) imports from here only; :mod:`wbc_jax_cli.main` puts them together.
"""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INPUT, EXIT_ENV, EXIT_INTERRUPTED = 0, 1, 2, 3, 4, 130
EXIT_CODES_TEXT = ("exit codes: 0 ok; 1 the job failed (robot fell, check failed); 2 usage error; "
                   "3 bad input data (robot, dataset, log, parameter file); 4 environment (output folder "
                   "not writable, no GPU, no OpenGL, module missing); 130 interrupted")
PROG = "wbc-jax"
DEVICE_HELP = "JAX device (default auto: a GPU when there is one)"


class CliError(Exception):
    """A one-line error with its exit code."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit code 2) and examples kept as written."""

    def __init__(self, *a, **kw):
        kw.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*a, **kw)

    def error(self, message):
        raise CliError(f"{self.prog}: {message} (see {self.prog} --help)", EXIT_USAGE)


def epilog(example: str, more: str = "") -> str:
    """The end of a subcommand's ``--help``: its example, ``more``, the exit codes."""
    text = "example:\n  " + example + "\n"
    if more:
        text += "\n" + textwrap.fill(more, 92) + "\n"
    return text + "\n" + textwrap.fill(EXIT_CODES_TEXT, 92)


# --- shared options ----------------------------------------------------------------------------------

def add_robot(p, default="iCubGazeboV2_5", required=False):
    kw = {"required": True} if required else {"default": default}
    p.add_argument("--robot", **kw, help="robot name (wbc-jax models list) or a generated .xml / .urdf path"
                   + ("" if required else f" (default {default})"))


def add_device(p):
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto", help=DEVICE_HELP)


def add_common(p, out_default, *, batch=True, seed=True, precisions=("float32", "float64"), default_precision=None):
    """``--out``, ``--batch``, ``--seed``, ``--precision`` (only the ``precisions`` the job runs
    in are offered) and ``--device``."""
    p.add_argument("--out", default=out_default, help=f"output folder (default {out_default})")
    if batch:
        p.add_argument("--batch", type=int, default=1, help="robots simulated at once (default 1)")
    if seed:
        p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--precision", choices=tuple(precisions), default=default_precision or precisions[-1],
                   help=f"floating-point precision (default {default_precision or precisions[-1]}"
                        + ("" if len(precisions) == 2 else f"; this job supports {', '.join(precisions)} only") + ")")
    p.set_defaults(_precisions=precisions)
    add_device(p)


def add_progress(p):
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar and no host callback in the compiled loop (e.g. for timing on a GPU)")


# --- checks done before anything heavy is imported ---------------------------------------------------

def check_robot(name: str) -> str:
    p = Path(name)
    if p.suffix.lower() in (".xml", ".mjcf", ".urdf"):
        if not p.is_file():
            raise CliError(f"robot model file not found: {p}", EXIT_INPUT)
        return name
    from wbc_jax.errors import ModelError
    from wbc_jax.robot.description import find_description

    try:
        desc = find_description(name)
        names = desc.robot_names()
    except ModelError as e:
        raise CliError(f"unknown robot {name!r}: {e}; pass a generated model file "
                       "(wbc-jax models build writes models/build/<robot>_<scene>.xml)", EXIT_INPUT) from None
    except KeyError as e:
        raise CliError(f"{e} (or a generated .xml / .urdf path)", EXIT_INPUT) from None
    if name not in names and name != desc.name:
        raise CliError(f"unknown robot {name!r}; known: {', '.join(names)} (or a generated .xml / .urdf path)",
                       EXIT_INPUT)
    return name


def check_file(path, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise CliError(f"{what} not found: {p}", EXIT_INPUT)
    return p


def positive(args, *names, allow_zero=()):
    for n in names:
        v = getattr(args, n, None)
        if v is None:
            continue
        if v < 0 or (v == 0 and n not in allow_zero):
            raise CliError(f"--{n.replace('_', '-')} must be {'>= 0' if n in allow_zero else '> 0'}, got {v}",
                           EXIT_USAGE)


def finite(args, *names):
    """Each option ``names`` (a number or a list of numbers; ``None``: not given) is finite."""
    import math

    for n in names:
        v = getattr(args, n, None)
        for x in (v if isinstance(v, (list, tuple)) else () if v is None else (v,)):
            if not math.isfinite(x):
                raise CliError(f"--{n.replace('_', '-')} must be a finite number, got {x}", EXIT_USAGE)


def counts(args, *names):
    """Each option ``names`` (a list of integers, e.g. batch sizes or iteration counts) holds
    numbers >= 1 only."""
    for n in names:
        bad = [x for x in (getattr(args, n, None) or ()) if x < 1]
        if bad:
            raise CliError(f"--{n.replace('_', '-')} takes numbers >= 1, got {' '.join(map(str, bad))}", EXIT_USAGE)


def check_with(check, *args):
    """``check(*args)``'s ``ValueError`` as a usage error."""
    try:
        check(*args)
    except ValueError as e:
        raise CliError(str(e), EXIT_USAGE) from None


def apply_device_and_precision(args):
    """Select the JAX platform (before the first computation of this process) and the precision."""
    prec = getattr(args, "precision", None)
    if prec is not None and prec not in getattr(args, "_precisions", (prec,)):
        raise CliError(f"--precision {prec} is not supported by this job (it runs in "
                       f"{', '.join(args._precisions)})", EXIT_USAGE)
    device = getattr(args, "device", "auto")
    import jax

    if device != "auto":
        want = "cpu" if device == "cpu" else "gpu"
        try:
            from jax._src import xla_bridge

            started = xla_bridge.backends_are_initialized()
        except (ImportError, AttributeError):
            started = True
        if not started:
            jax.config.update("jax_platforms", "cpu" if device == "cpu" else "cuda")
        try:
            devs = jax.devices()
        except Exception as e:  # noqa: BLE001 - RuntimeError, or an AssertionError inside jax (0.10)
            why = str(e).splitlines()[0] if str(e) else "no backend"
            raise CliError(f"--device {device}: no {want.upper()} here ({why})", EXIT_ENV) from None
        if devs[0].platform != want:
            raise CliError(f"--device {device}: no {want.upper()} here (JAX runs on {devs[0].platform})", EXIT_ENV)
    if prec == "float64":
        jax.config.update("jax_enable_x64", True)


# --- outputs and the run record ----------------------------------------------------------------------

def record(folder, argv, args):
    from wbc_jax.runinfo import RunRecord

    opts = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "func"}
    return RunRecord(folder, argv, opts).start()


def out_dir(path) -> Path:
    from wbc_jax.runinfo import OutputError, prepare_output_dir

    try:
        return prepare_output_dir(path)
    except OutputError as e:
        raise CliError(str(e), EXIT_ENV) from e


def out_file(path) -> Path:
    from wbc_jax.runinfo import OutputError, prepare_output_file

    try:
        return prepare_output_file(path)
    except OutputError as e:
        raise CliError(str(e), EXIT_ENV) from e


def record_beside(path: Path) -> tuple[Path, str]:
    """The folder and name of the run record of a job that writes one file: ``<stem>.run.json``
    beside it."""
    return path.parent, path.stem + ".run.json"


def run_recorded(folder, argv, args, job, record_name="run.json"):
    """Run ``job()`` (returns ``(exit_code, extra dict)``) with the run record of ``folder``."""
    from wbc_jax.runinfo import RunRecord

    opts = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "func"}
    rec = RunRecord(folder, argv, opts, name=record_name).start()
    try:
        code, extra = job()
    except CliError as e:
        rec.finish(e.code, error=str(e))
        raise
    except BaseException as e:
        rec.finish(EXIT_INTERRUPTED if isinstance(e, KeyboardInterrupt) else EXIT_FAILED,
                   error=f"{type(e).__name__}: {e}")
        raise
    rec.finish(code, **(extra or {}))
    return code


def options(args, *names) -> list:
    """The options ``names`` of ``args`` as a module's command line: ``--name value`` (a list or
    tuple: ``--name`` and its values; ``True``: the flag alone), left out where ``None``,
    ``False`` or empty."""
    argv = []
    for n in names:
        v = getattr(args, n)
        if v is None or v is False or (isinstance(v, (list, tuple)) and not v):
            continue
        flag = "--" + n.replace("_", "-")
        argv += [flag] if v is True else [flag, *map(str, v)] if isinstance(v, (list, tuple)) else [flag, str(v)]
    return argv


def forward_job(module, argv, out, results):
    """A job for :func:`run_recorded`: ``main(argv)`` of the module named ``module`` (imported
    when the job runs), then ``results in OUT``; the record names the result file ``results``."""

    def job():
        import importlib

        code = call_main(importlib.import_module(module).main, argv)
        print(f"results in {out}")
        return code, {"results": results}

    return job


def call_main(fn, argv):
    """Call a module's ``main(argv)``; its return value or ``SystemExit`` code as an exit code."""
    try:
        r = fn(list(argv))
    except SystemExit as e:
        if isinstance(e.code, str):
            raise CliError(e.code.removeprefix("error: "), EXIT_INPUT) from None
        return int(e.code or 0)
    return int(r) if isinstance(r, int) and not isinstance(r, bool) else EXIT_OK
