"""``wbc-jax``: one command line for every job of the toolkit.

    wbc-jax models list|build|inspect       robot models (URDF + description -> MJX-ready MJCF)
    wbc-jax run double-support              paper §4.4, first experiment (CoM sinusoid on two feet)
    wbc-jax run four-contacts               paper §4.4, second experiment (feet + forearms on a table)
    wbc-jax run counterexample              Appendix B: global CoP inside while both feet tip
    wbc-jax run actuation-study             motor coefficients in the closed loop (eq. 3-4)
    wbc-jax run estimation-noise            external-wrench estimation under F/T noise
    wbc-jax run identified-model-study      the closed loop with CAD, identified and true models
    wbc-jax run qp-vs-analytic              a low-friction case only the QP controller handles
    wbc-jax run qp-force-reg                the QP's force regularization weight in the closed loop
    wbc-jax run tune                        gradient tuning of the gains through the closed loop
    wbc-jax sweep                           a batched parameter sweep from a design file
    wbc-jax identify simulate-dataset|inertial|simulate-log|motors
    wbc-jax bench dynamics|closed-loop|identification|loop-components
    wbc-jax bench qp|qp-float32-accuracy    the QP controller's speed and float32 accuracy
    wbc-jax bench sweep-baseline            the MuJoCo C Python-loop baseline of a sweep
    wbc-jax bench report FILE...            Markdown tables of bench dynamics results
    wbc-jax render RUN_DIR                  filmstrip PNG and GIF of a saved rollout

Every job writes into its own output folder (``--out``): its results (``metrics.json`` or the
job's JSON and files), its plots, and ``run.json`` (:mod:`wbc_jax.runinfo`: the argv, every
resolved option, the code version and git commit, the devices and library versions), so any
figure can be traced back to the command that made it. Jobs that write one file (``identify``)
write ``<file stem>.run.json`` beside it.

Exit codes: 0 success; 1 the job ran but failed (the robot fell, a check of the experiment
failed, an unexpected error); 2 usage error (unknown option, bad or contradictory values);
3 bad input data (unknown robot, missing or malformed dataset, log or parameter file); 4 the
environment cannot run the job (output folder not writable, no GPU for ``--device gpu``, no
OpenGL for ``render``, a module that is not installed); 130 interrupted. Errors are one line
on stderr (``WBC_JAX_DEBUG=1`` adds the traceback of unexpected errors).
"""

from __future__ import annotations

import os
import sys
import textwrap

from wbc_jax_cli import bench, identify, models, render, run, sweep
from wbc_jax_cli.common import (  # noqa: F401 - the exit codes and CliError are part of this module's interface
    EXIT_CODES_TEXT, EXIT_ENV, EXIT_FAILED, EXIT_INPUT, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, PROG, CliError, Parser)
from wbc_jax_cli.identify import prescribed_motion_dataset  # noqa: F401 - importable from here as before
from wbc_jax_cli.models import inspect_robot  # noqa: F401 - importable from here as before (notebooks)

#: The command groups, in the order of ``wbc-jax --help``.
GROUPS = (models, run, sweep, identify, bench, render)


def build_parser() -> Parser:
    top = Parser(prog=PROG, description=__doc__.split("\n\n")[0] + "\n\n" + textwrap.dedent(
        __doc__.split("\n\n")[1]), epilog=textwrap.fill(EXIT_CODES_TEXT, 92))
    sub = top.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for group in GROUPS:
        group.register(sub)
    return top


def _dispatch(argv):
    if argv and argv[0] == "sweep":
        return sweep.run_sweep(argv[1:], argv)
    parser = build_parser()
    if not argv:
        parser.print_help()
        return EXIT_USAGE
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):  # a group without its action
        group = parser._subparsers._group_actions[0].choices[argv[0]]
        choices = sorted(group._subparsers._group_actions[0].choices) if group._subparsers else []
        raise CliError(f"{PROG} {argv[0]}: give one of {', '.join(choices)} (see {PROG} {argv[0]} --help)",
                       EXIT_USAGE)
    return args.func(args, argv)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return int(_dispatch(argv) or 0)
    except SystemExit as e:  # --help (code 0)
        return int(e.code or 0) if not isinstance(e.code, str) else EXIT_FAILED
    except CliError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:  # noqa: BLE001 - one line unless asked for the traceback
        from wbc_jax.errors import WbcError

        if os.environ.get("WBC_JAX_DEBUG"):
            raise
        if isinstance(e, WbcError):
            print(f"error: {e}".splitlines()[0], file=sys.stderr)
            return EXIT_INPUT
        print(f"error: {type(e).__name__}: {e}".splitlines()[0] + " (WBC_JAX_DEBUG=1 for the traceback)",
              file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
