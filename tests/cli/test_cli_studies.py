"""The ``wbc-jax`` subcommands of the studies and benchmarks beyond the paper's experiments:
``run identified-model-study|qp-vs-analytic|qp-force-reg|tune`` and ``bench qp|
qp-float32-accuracy|sweep-baseline|report``.

Fast: every one's ``--help`` (its usage names it, its example parses), and bad numbers refused
with a one-line usage error naming the option before anything is written. ``bench report`` runs
for real (it only formats JSON); the tiniest QP accuracy run is in the full suite only (slow: it
compiles the QP-TSID in both precisions). The other jobs compile closed loops (or reverse mode
through one) for minutes on a CPU: their examples are parsed here, not run.
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest

from tests.conftest import assert_run_record, call_main, cli_example
from wbc_jax_cli import main as cli

ROOT = Path(__file__).resolve().parents[2]
COMMANDS = [("run", "identified-model-study"), ("run", "qp-vs-analytic"), ("run", "qp-force-reg"), ("run", "tune"),
            ("bench", "qp"), ("bench", "qp-float32-accuracy"), ("bench", "sweep-baseline"), ("bench", "report")]


def call(*argv):
    """``(exit code, stdout, stderr)`` of ``wbc-jax argv`` in this process."""
    return call_main(cli.main, argv)


example = cli_example


def _moved(argv, folder):
    """``argv`` with the value of its ``--out`` replaced by ``folder``."""
    argv = list(argv)
    argv[argv.index("--out") + 1] = str(folder)
    return argv


def _run_record(path):
    """The ``run.json``-style record at ``path`` (a file), checked as every job's."""
    return assert_run_record(Path(path).parent, Path(path).name)


@pytest.mark.parametrize("path", COMMANDS, ids=" ".join)
def test_help_names_the_subcommand_and_its_example_parses(path):
    code, out, err = call(*path, "--help")
    assert code == 0, err
    assert out.startswith(f"usage: wbc-jax {' '.join(path)} "), out[:200]
    assert out.index("example:") < out.index("exit codes:")
    args = cli.build_parser().parse_args(example(*path))
    assert callable(args.func)
    code, top, _ = call("--help")
    assert code == 0 and f"wbc-jax {path[0]} " in top and path[1] in top  # the overview of wbc-jax --help


def test_command_tables_of_the_docs_parse():
    """Every ``wbc-jax`` command of the command tables of README.md and docs/command-line.md is a
    command line the parser accepts (``sweep`` parses its own options: named only)."""
    parser = cli.build_parser()
    seen = set()
    for doc in ("README.md", "docs/command-line.md"):
        for line in (ROOT / doc).read_text().splitlines():
            if line.startswith("| `wbc-jax "):
                argv = shlex.split(line.split("`")[1])[1:]
                seen.add(tuple(argv[:2]))
                if argv[0] != "sweep":
                    assert callable(parser.parse_args(argv).func), (doc, line)
    assert set(COMMANDS) <= seen


BAD = [
    (["run", "identified-model-study", "--samples", "0"], "--samples"),
    (["run", "identified-model-study", "--contact-cases", "-1"], "--contact-cases"),
    (["run", "identified-model-study", "--duration", "0.5"], "--duration"),
    (["run", "qp-vs-analytic", "--duration", "1"], "--duration"),
    (["run", "qp-vs-analytic", "--friction", "0"], "--friction"),
    (["run", "qp-vs-analytic", "--amplitude", "nan"], "--amplitude"),
    (["run", "qp-vs-analytic", "--qp-iters", "0"], "--qp-iters"),
    (["run", "qp-vs-analytic", "--controllers", "qp,mpc"], "--controllers"),
    (["run", "qp-force-reg", "--duration", "0.5"], "--duration"),
    (["run", "qp-force-reg", "--values", "1e-3", "-0.001"], "--values"),
    (["run", "qp-force-reg", "--weight", "internal_force_reg", "--values", "inf"], "--values"),
    (["run", "tune", "--steps", "0"], "--steps"),
    (["run", "tune", "--batch", "0"], "--batch"),
    (["run", "tune", "--fd-duration", "-0.05"], "--fd-duration"),
    (["run", "tune", "--lr", "nan"], "--lr"),
    (["bench", "qp", "--batch", "1", "0"], "--batch"),
    (["bench", "qp", "--iters", "0"], "--iters"),
    (["bench", "qp", "--repeats", "0"], "--repeats"),
    (["bench", "qp", "--warm-iters", "4", "-1"], "--warm-iters"),
    (["bench", "qp", "--batch", "x"], "--batch"),
    (["bench", "qp-float32-accuracy", "--batch", "0"], "--batch"),
    (["bench", "qp-float32-accuracy", "--chunk", "0"], "--chunk"),
    (["bench", "qp-float32-accuracy", "--force-reg", "0"], "--force-reg"),
    (["bench", "qp-float32-accuracy", "--internal-force-reg", "-1"], "--internal-force-reg"),
    (["bench", "sweep-baseline", "--rollouts", "0"], "--rollouts"),
    (["bench", "sweep-baseline", "--size", "-8"], "--size"),
    (["bench", "sweep-baseline", "--duration", "nan"], "--duration"),
]


@pytest.mark.parametrize("argv, option", BAD, ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_bad_number_is_a_usage_error_naming_the_option(argv, option, tmp_path):
    code, out, err = call(*argv, "--out", tmp_path / "out")
    assert code == cli.EXIT_USAGE, (code, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and option in lines[0], err
    assert "Traceback" not in out + err
    assert not (tmp_path / "out").exists()


def test_bench_sweep_baseline_checks_the_design_before_writing(tmp_path):
    code, _, err = call("bench", "sweep-baseline", "--design", tmp_path / "none.json", "--out", tmp_path / "out")
    assert code == cli.EXIT_INPUT and "design file not found" in err
    code, _, err = call("bench", "sweep-baseline", "--duration", "0.5", "--out", tmp_path / "out")
    assert code == cli.EXIT_INPUT and "must exceed settle" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_bench_report_prints_and_writes_the_tables(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)  # the example names a measured file of the clone
    argv = example("bench", "report")
    code, out, err = call(*argv)
    assert code == 0, err
    src = json.loads(Path(argv[-1]).read_text())
    assert out.startswith(f"**{src['device']}**") and "| batch | bundle samples/s |" in out
    assert all(f"| {r['batch']} |" in out for r in src["results"])
    code, out2, err = call(*argv, argv[-1], "--out", tmp_path / "tables.md")
    assert code == 0, err
    text = (tmp_path / "tables.md").read_text()
    assert text.count("| batch | bundle samples/s |") == 2 and text in out2
    rec = _run_record(tmp_path / "tables.run.json")
    assert rec["options"]["files"] == [argv[-1]] * 2
    (tmp_path / "other.json").write_text(json.dumps({"rows": []}))
    (tmp_path / "broken.json").write_text("{")
    for name, text in (("other.json", "not a report of wbc-jax bench dynamics"), ("broken.json", "not valid JSON"),
                       ("none.json", "not found")):
        code, _, err = call("bench", "report", tmp_path / name, "--out", tmp_path / "bad.md")
        assert code == cli.EXIT_INPUT and text in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "bad.md").exists() and not (tmp_path / "bad.run.json").exists()


@pytest.mark.slow  # compiles the QP-TSID's construction and solve in float64 and in float32 (about 25 s)
def test_bench_qp_float32_accuracy_tiny_run(tmp_path):
    argv = _moved(example("bench", "qp-float32-accuracy"), tmp_path / "acc") + ["--batch", "1", "--chunk", "1",
                                                                                "--iters", "2"]
    code, _, err = call(*argv)
    assert code == 0, err
    doc = json.loads((tmp_path / "acc" / "qp_float32_accuracy.json").read_text())
    assert doc["batch"] == 1 and doc["iters"] == 2 and doc["seed"] == 1 and doc["robot"] == "iCubGazeboV2_5"
    assert set(doc["runs"]) == {"float64", "rounded", "float32"}
    assert doc["runs"]["float32"]["tau_rel_err"]["max"] >= 0 and "cost_rel_excess" in doc["runs"]["rounded"]
    rec = _run_record(tmp_path / "acc" / "run.json")
    assert rec["options"]["batch"] == 1 and rec["results"] == "qp_float32_accuracy.json"
    assert "qp_float32_accuracy.json" in rec["outputs"]


# About 40 s of compilation on a 2-core CPU (the unbatched and the vmapped solve and controller
# step): left out of the default run, run with ``pytest -m expensive tests/cli/test_cli_studies.py``.
@pytest.mark.slow
@pytest.mark.expensive
def test_bench_qp_tiny_run(tmp_path):
    argv = _moved(example("bench", "qp"), tmp_path / "qp") + ["--batch", "1", "--iters", "2", "--repeats", "1",
                                                              "--precision", "float32", "--proxqp"]
    code, _, err = call(*argv)
    assert code == 0, err
    doc = json.loads((tmp_path / "qp" / "qp_benchmark.json").read_text())
    assert doc["dtype"] == "float32" and doc["iters"] == 2 and doc["qp_sizes"]["n"] > 0
    assert doc["batch_1"]["solve_us"] > 0 and doc["batch_1"]["step_us"] > 0
    assert "solved_fraction" in doc["batch_1"] and "solved_fraction" in doc["rows"][0]
    # the default warm-started case at the closed loop's iterations, with its solved fraction
    assert [w["iters"] for w in doc["warm_started"]] == [25] and 0 <= doc["warm_started"][0]["solved_fraction"] <= 1
    one = doc["one_robot_step"]  # the same step through ProxQP: solved, the same torques
    assert one["wbc_jax"]["step_us"] > 0 and one["proxqp"]["step_us"] > 0 and one["proxqp"]["solved"]
    assert one["tau_max_abs_difference_Nm"] < 1e-2  # float32 here (1e-8 N m in float64)
    assert [r["batch"] for r in doc["rows"]] == [1] and doc["rows"][0]["solve_us_per_robot"] > 0
    rec = _run_record(tmp_path / "qp" / "run.json")
    assert rec["options"]["batch"] == [1] and rec["options"]["precision"] == "float32"


def test_options_reach_the_modules(tmp_path, monkeypatch):
    """The jobs that compile closed loops for minutes, with their computation replaced: each
    subcommand hands its options to its module's ``main``, which parses them, and records the
    run."""
    import numpy as np

    from experiments import (
        closed_loop_benchmark,
        identified_model_study,
        qp_force_reg,
        qp_vs_analytic,
        sweep_baseline,
        tune,
    )

    seen = {}
    monkeypatch.setattr(tune, "run", lambda a: seen.setdefault("tune", a))
    monkeypatch.setattr(qp_vs_analytic, "run_one",
                        lambda c, a: (seen.setdefault(c, a) and {"c": c}, {"t": np.zeros(1)}))
    monkeypatch.setattr(qp_force_reg, "run_case", lambda case, values, duration, dtype, weight: (
        seen.setdefault(case, (values, duration, dtype, weight)) and {"rows": {}}, np.zeros((len(values), 1, 1))))
    monkeypatch.setattr(identified_model_study, "run", lambda *a: seen.setdefault("study", a) and {})
    monkeypatch.setattr(identified_model_study, "table", lambda res: "table")
    monkeypatch.setattr(sweep_baseline, "run_baseline", lambda d, table, n: seen.setdefault("baseline", (d, n)) and {})
    monkeypatch.setattr(closed_loop_benchmark, "run", lambda a: seen.setdefault("closed", a) and {})
    jobs = [
        ("run", "tune", "--steps", "3", "--lr", "0.1", "--precision", "float32"),
        ("run", "qp-vs-analytic", "--controllers", "qp", "--qp-iters", "7", "--friction", "0.5"),
        ("run", "qp-force-reg", "--values", "1e-3", "--weight", "internal_force_reg", "--duration", "2"),
        ("run", "identified-model-study", "--samples", "300", "--duration", "2", "--contact-cases", "0", "--seed",
         "3"),
        ("bench", "sweep-baseline", "--size", "8", "--rollouts", "1", "--duration", "1.5"),
        ("bench", "closed-loop", "--batch", "1", "8", "--duration", "0.5", "--chunk", "8", "--stages",
         "--precision", "float32"),
    ]
    for argv in jobs:
        code, _, err = call(*argv, "--out", tmp_path / argv[1])
        assert code == 0, (argv, err)
        assert _run_record(tmp_path / argv[1] / "run.json")["options"]["out"] == str(tmp_path / argv[1])
    a = seen["tune"]
    assert (a.steps, a.lr, a.float32, a.batch, a.out) == (3, 0.1, True, 8, str(tmp_path / "tune"))
    assert "analytic" not in seen and (seen["qp"].qp_iters, seen["qp"].friction) == (7, 0.5)
    assert seen["paper"][0] == [1e-3] and seen["paper"][1:] == (2.0, seen["paper"][2], "internal_force_reg")
    assert (tmp_path / "qp-force-reg" / "qp_internal_force_reg_float64.json").is_file()
    assert seen["study"] == ("iCubGazeboV2_5", 300, 2.0, 3, str(tmp_path / "identified-model-study"), 0)
    a = seen["closed"]
    assert (a.batches, a.duration, a.chunk, a.stages, a.float32, a.experiment) == ([1, 8], 0.5, 8, True, True,
                                                                                   "double_support")
    d, n = seen["baseline"]
    assert (d["size"], d["duration"], n) == (8, 1.5, 1)
    assert (tmp_path / "sweep-baseline" / "sweep_baseline.json").is_file()
