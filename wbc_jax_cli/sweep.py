"""``wbc-jax sweep``: a batched parameter sweep of the closed loop from a design, forwarded to
``python -m experiments.sweep`` (which parses its own options), with the run record."""

from __future__ import annotations

import argparse

from wbc_jax_cli.common import EXIT_ENV, EXIT_OK, PROG, CliError, call_main, check_file, epilog, out_dir, run_recorded

NAME = f"{PROG} sweep"
EXAMPLE = "wbc-jax sweep --design default --size 8 --out results/sweep"
SWEEP_HELP = """usage: wbc-jax sweep [--design default|FILE] [--size N] [--out DIR] [...]

Run a batched parameter sweep of the closed loop from a design (forwarded to
python -m experiments.sweep; its own --help lists every option). The sweep writes
DIR/summary.json and its chunk files; wbc-jax adds DIR/run.json.
"""
FORWARDED_NOTE = ("wbc-jax sweep forwards these options to python -m experiments.sweep; the sweep writes "
                  "OUT/summary.json and its chunk files, wbc-jax adds OUT/run.json.")


def _sweep_main(sweep, argv_rest):
    return call_main(lambda argv: sweep.main(argv, prog=NAME), argv_rest)


def run_sweep(argv_rest, argv):
    """``wbc-jax sweep ARGV_REST`` (``argv`` the whole command line, for the run record)."""
    import importlib

    try:
        sweep = importlib.import_module("experiments.sweep")
    except ModuleNotFoundError as e:
        if e.name in ("experiments.sweep", "experiments"):
            if any(a in ("-h", "--help") for a in argv_rest):
                print(SWEEP_HELP + "\n" + epilog(EXAMPLE))
                return EXIT_OK
            raise CliError("wbc-jax sweep: this installation has no experiments.sweep module", EXIT_ENV) from None
        raise
    if any(a in ("-h", "--help") for a in argv_rest):
        code = _sweep_main(sweep, argv_rest)  # the sweep's own usage and options, then the example
        if code == EXIT_OK:
            print("\n" + epilog(EXAMPLE, FORWARDED_NOTE))
        return code
    out = None
    for i, a in enumerate(argv_rest):
        if a == "--out" and i + 1 < len(argv_rest):
            out = argv_rest[i + 1]
        elif a.startswith("--out="):
            out = a.split("=", 1)[1]
    if "--design" in argv_rest:
        d = argv_rest[argv_rest.index("--design") + 1] if argv_rest.index("--design") + 1 < len(argv_rest) else None
        if d is not None and d != "default":
            check_file(d, "design file")
    if out is None:
        return _sweep_main(sweep, argv_rest)
    folder = out_dir(out)
    ns = argparse.Namespace(forwarded=list(argv_rest))
    return run_recorded(folder, argv, ns, lambda: (_sweep_main(sweep, argv_rest), {}), record_name="run.json")


def register(sub):
    """Add ``sweep`` to the subcommands ``sub`` of ``wbc-jax``: listed in ``wbc-jax --help``;
    its options are parsed by experiments.sweep (``main`` dispatches ``sweep`` to :func:`run_sweep`
    before argparse)."""
    sub.add_parser("sweep", help="a batched parameter sweep from a design file (experiments.sweep)",
                   add_help=False)
