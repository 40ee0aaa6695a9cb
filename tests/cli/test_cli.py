"""The ``wbc-jax`` command line, the rendering of saved rollouts and the notebooks.

Every subcommand's ``--help`` example is taken from the help text and run as written, with its
``results/`` folder moved to a temporary one and options that make it tiny appended (argparse
keeps the last value). The slow examples (the closed-loop experiments, whose compilation takes
tens of seconds on a CPU, the identification chain) run once, in this process, when a test first
needs them; the notebooks then read what the commands wrote (``WBC_JAX_RESULTS``) at their
reduced size (``WBC_JAX_NOTEBOOK_SMALL=1``). The counterexample's example and notebook run in tests/contacts/test_counterexample.py, on the sweep
its tests compiled; the sweep study's notebook in tests/experiments/test_sweep.py, on the
reference sweep.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import assert_run_record, call_main, cli_example, moved_results, run_notebook

from wbc_jax_cli import main as cli

pytestmark = pytest.mark.slow  # closed loops / examples: in the full suite, not in -m 'not slow'

ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(tempfile.mkdtemp(prefix="wbc_jax_cli_"))  # the examples' results/ (shared with the notebooks)
TINY = {
    # (double support: the metrics' window starts after the 1 s of settling)
    ("run", "double-support"): ["--duration", "1.05", "--render-frames", "3", "--gif-frames", "2"],
    # the forearms start just above the table: S5 at about 0.6 s, then 1.2 s of regulated arm forces
    ("run", "four-contacts"): ["--duration", "1.8", "--start-elbow-delta", "-0.04", "--posture-ramp", "0.2", "0.5",
                               "--render-frames", "3", "--gif-frames", "2"],
    ("identify", "simulate-dataset"): ["--simulator", "prescribed"],  # no MJX compilation
    ("identify", "simulate-log"): ["--duration", "10"],
    ("bench", "dynamics"): ["--batch", "1", "--repeats", "1", "--no-peer", "--no-split", "--no-estimation",
                            "--no-single"],
    ("run", "estimation-noise"): ["--cases", "6"],
    ("bench", "identification"): ["--samples", "300", "--trajectories", "2", "--held-out", "1",
                                  "--contact-cases", "4", "--simulator", "prescribed"],  # no MJX compilation
    # (no plant_step: one more MJX step to compile; the harness is the same for every case)
    ("bench", "loop-components"): ["--batch", "1", "--cases", "control_step,svd_6x12_default"],
}
SUBCOMMANDS = [("models", "list"), ("models", "build"), ("models", "inspect"), ("run", "double-support"),
               ("run", "four-contacts"), ("run", "counterexample"), ("run", "actuation-study"),
               ("run", "estimation-noise"), ("identify", "simulate-dataset"), ("identify", "inertial"),
               ("identify", "simulate-log"), ("identify", "motors"), ("bench", "dynamics"),
               ("bench", "closed-loop"), ("bench", "identification"), ("bench", "loop-components"), ("render",),
               ("sweep",)]


def _env():
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    return env


def call(*argv):
    """``(exit code, stdout, stderr)`` of ``wbc-jax argv`` in this process."""
    return call_main(cli.main, argv)


def example(*path) -> list:
    """The example of ``wbc-jax PATH --help``, as argv (without ``wbc-jax``), results/ moved."""
    return moved_results(cli_example(*path), SHARED)


def tiny(*path):
    return example(*path) + TINY.get(tuple(path), [])


# --- the slow examples, run in this process when a test first needs them ----------------------------------

JOBS = {  # name: the examples it runs, in order
    "four-contacts": [("run", "four-contacts")],
    "double-support": [("run", "double-support")],
    "identify": [("identify", "simulate-dataset"), ("identify", "inertial"), ("identify", "simulate-log"),
                 ("identify", "motors")],
    "studies": [("run", "estimation-noise"), ("bench", "loop-components"), ("bench", "identification")],
}  # (run actuation-study's example: tests/sim/test_closed_loop_actuation.py, on the program its tests compiled;
#    bench closed-loop's options: tests/cli/test_cli_studies.py, its computation replaced: a benchmark, whose
#    closed loop of its own would be compiled for the example only)


@pytest.fixture(scope="module", autouse=True)
def _shared_results():
    """The examples' results/ folder, removed when the module's tests are done."""
    yield
    shutil.rmtree(SHARED, ignore_errors=True)


@functools.lru_cache(maxsize=None)
def job(name):
    """``(exit code, [argv of each example], log)`` of a slow job: its examples run in order in
    this process (stopping at the first that fails), the log their stdout and stderr, each
    followed by ``EXIT <code>``. In this process rather than in concurrent subprocesses: on a
    2-core machine the extra processes only compete with the two test workers, and each of them
    would import JAX and MuJoCo and compile the robot's setup again."""
    argvs = [tiny(*p) for p in JOBS[name]]
    parts, code = [], 0
    for argv in argvs:
        code, out, err = call(*argv)
        parts += [out, err, f"EXIT {code}\n"]
        if code:
            break
    log = "".join(parts)
    (SHARED / f"{name}.log").write_text(log)
    return code, argvs, log


def closed_loop_run(name):
    code, argvs, log = job(name)
    return code, argvs[0], log


_run_record = assert_run_record


# --- help, examples ------------------------------------------------------------------------------------

def test_help_of_every_subcommand_names_a_parsable_command():
    parser = cli.build_parser()
    for path in SUBCOMMANDS:
        code, out, err = call(*path, "--help")
        assert code == 0, (path, err)
        assert "example:" in out and "exit codes:" in out, path
        argv = example(*path)
        if path != ("sweep",):
            args = parser.parse_args(argv)
            assert callable(args.func)
    code, out, _ = call("--help")
    assert code == 0 and all(f" {p[0]} " in out or f"{p[0]}" in out for p in SUBCOMMANDS)


def test_sweep_help_usage_names_the_subcommand():
    """``wbc-jax sweep --help`` (experiments.sweep's own parser) names itself ``wbc-jax sweep``."""
    code, out, err = call("sweep", "--help")
    assert code == 0, err
    assert out.startswith("usage: wbc-jax sweep"), out[:200]
    assert out.index("--design") < out.index("example:") < out.index("exit codes:")


def _parsers(parser, path=()):
    """``(path, parser)`` of ``parser`` and of every sub-parser below it."""
    import argparse

    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, path + (name,))


def test_parser_every_option_has_a_help_text():
    import argparse

    missing = [(" ".join(path), a.option_strings or a.dest) for path, p in _parsers(cli.build_parser())
               for a in p._actions if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))
               and not (a.help or "").strip()]
    assert not missing, missing


def test_parser_float64_only_jobs_offer_only_float64():
    """The jobs whose experiment forces x64 take ``--precision float64`` only; the others both."""
    only64 = {("run", "four-contacts"), ("run", "counterexample"), ("run", "actuation-study"),
              ("run", "estimation-noise"), ("run", "identified-model-study"), ("run", "qp-vs-analytic"),
              ("bench", "identification")}
    for path, p in _parsers(cli.build_parser()):
        for a in p._actions:
            if "--precision" in a.option_strings:
                want = ("float64",) if path in only64 else ("float32", "float64")
                assert tuple(a.choices) == want, path
    code, _, err = call("run", "counterexample", "--precision", "float32")
    assert code == cli.EXIT_USAGE and "invalid choice: 'float32'" in err


def test_run_summary_usage_instead_of_the_metrics_json():
    """The closed-loop jobs print a few headline metrics, not the experiment's JSON dump (the
    examples' own output: test_closed_loop_examples_write_their_folder)."""
    from wbc_jax_cli import run

    lines = run.summary_lines({"com_rms_error_m": [1e-4, 2e-3, 3e-5], "min_cop_margin_m": 0.0123, "fell": False,
                             "tsid_ok_fraction": 1.0, "torque_estimation_rms_Nm": None, "duration_s": 1.05,
                             "batch": 1, "sim_seconds_per_wall_second": 0.5, "compile_s": 12.0, "other": 1})
    assert [ln.split("  ")[0] for ln in lines] == ["CoM error RMS", "min CoP margin", "fell", "TSID ok",
                                                   "simulated"]
    assert "y 2 mm" in lines[0] and "12.3 mm" in lines[1] and lines[2].endswith("no")
    four = run.summary_lines({"fsm_states_visited": [1, 2, 5], "arm_force_rel_error": None})
    assert four[0].endswith("S1 -> S2 -> S5") and "not measured" in four[1]


def test_models_list_inspect_build(tmp_path):
    import wbc_jax
    from wbc_jax.dynamics import total_mass

    code, out, _ = call(*example("models", "list"))
    assert code == 0 and "iCubGazeboV2_5" in out.split()
    argv = example("models", "inspect")
    code, out, err = call(*argv)
    assert code == 0, err
    info = json.loads(Path(argv[argv.index("--out") + 1]).read_text())
    robot = wbc_jax.load_robot("iCubGazeboV2_5")
    assert info["n_joints"] == robot.n_joints == 32 and info["nv"] == 38
    assert [j["name"] for j in info["joints"]] == list(robot.joint_names)
    assert {s["name"] for s in info["ft_sensors"]} == set(robot.ft_sensor_names) and len(info["ft_sensors"]) == 6
    assert len(info["subtrees"]) == 7  # the six F/T sensors cut the iCub into seven sub-trees
    assert sum(len(s["bodies"]) for s in info["subtrees"]) == len(robot.body_names)
    assert info["mass_kg"] == pytest.approx(float(total_mass(robot)), rel=1e-12)
    assert sum(s["mass_kg"] for s in info["subtrees"]) == pytest.approx(info["mass_kg"], rel=1e-9)
    argv = example("models", "build")
    argv[argv.index("--out") + 1] = str(tmp_path / "build")
    code, out, err = call(*argv)
    assert code == 0, err
    xml = tmp_path / "build" / "iCubGazeboV2_5_table.xml"
    back = wbc_jax.load_robot(xml)
    assert back.nv == robot.nv and "table" in {back.mj_model.geom(i).name for i in range(back.mj_model.ngeom)}
    _run_record(tmp_path / "build")


def test_identify_examples():
    code, argvs, log = job("identify")
    assert code == 0 and log.count("EXIT 0") == 4, log[-3000:]
    import wbc_jax
    from wbc_jax.robot import parameter_file

    argv = argvs[1]
    params = Path(argv[argv.index("--out") + 1])
    doc = json.loads(params.read_text())
    assert doc["robot"] == "iCubGazeboV2_5" and doc["identification"]["n_base_parameters"] == 172  # F/T, pole
    robot = wbc_jax.load_robot("iCubGazeboV2_5", parameters=params)
    truth = json.loads((params.parent / "data_truth.json").read_text())
    cad, true = np.asarray(truth["cad_inertial_params"]), np.asarray(truth["true_inertial_params"])
    pi = parameter_file.load_inertial_parameters(params, robot)
    assert np.asarray(robot.inertial_params) == pytest.approx(pi)
    assert not np.allclose(pi, cad) and not np.allclose(pi, true)  # the fit moved away from CAD
    # ... and explains the data down to its noise (0.5 N, 0.02 N m): the residuals are the noise
    res, std = doc["identification"]["residual_rms"], truth["noise"]
    assert res["ft_force"] == pytest.approx(std["ft_force"], rel=0.1)
    assert res["ft_torque"] == pytest.approx(std["ft_torque"], rel=0.1)
    rec = _run_record(params.parent, "params.run.json")
    assert rec["options"]["data"].endswith("data.npz")
    argv = argvs[3]
    mp = json.loads(Path(argv[argv.index("--out") + 1]).read_text())["motors"]
    mt = json.loads((Path(argv[argv.index("--out") + 1]).parent / "motor_log_truth.json").read_text())["motors"]
    kt = np.array([[mp[m]["kt"], mt[m]["kt"]] for m in mt])
    assert np.max(np.abs(kt[:, 0] - kt[:, 1]) / kt[:, 1]) < 0.05


def test_bench_dynamics_example():
    argv = tiny("bench", "dynamics")
    code, out, err = call(*argv)
    assert code == 0, err
    folder = Path(argv[argv.index("--out") + 1])
    doc = json.loads((folder / "dynamics_benchmark.json").read_text())
    assert [r["batch"] for r in doc["results"]] == [1] and doc["results"][0]["bundle_samples_per_s"] > 0
    assert doc["single_call_us"] is None and doc["single_call_closed_over_us"] is None  # --no-single
    assert _run_record(folder)["options"]["batch"] == [1]


def _out(argv):
    return Path(argv[argv.index("--out") + 1])


def test_study_and_benchmark_examples():
    """The examples of run estimation-noise and bench loop-components / identification, each at
    a tiny size: every one exits 0 and leaves its files."""
    code, argvs, log = job("studies")
    assert code == 0 and log.count("EXIT 0") == 3, log[-3000:]
    noise, loopc, ident = (_out(a) for a in argvs)
    m = json.loads((noise / "metrics.json").read_text())
    assert m["force_error_N"]["median"] > 0 and np.isfinite(m["force_error_N"]["median"])
    assert _run_record(noise)["options"]["cases"] == 6
    rows = json.loads((loopc / "loop_components.json").read_text())["rows"]
    cases = {r["case"] for r in rows}
    assert cases == {"control_step", "svd_6x12_default"} and all(r["batch"] == 1 for r in rows)
    assert all(r["ms_per_call"] > 0 for r in rows)
    doc = json.loads((ident / "inertial_benchmark.json").read_text())
    assert doc["dataset"]["samples"] == 300 and doc["dataset"]["trajectories"] == 2
    assert doc["dataset"]["simulator"] == "prescribed"
    assert 0 < doc["base_parameters"]["n_base"] < doc["base_parameters"]["n_parameters"]
    assert doc["held_out_ft"] and "contact_wrench_estimation" in doc
    assert _run_record(ident)["options"]["samples"] == 300
    _run_record(loopc)


@pytest.mark.parametrize("name", ["double-support", "four-contacts"])
def test_closed_loop_examples_write_their_folder(name):
    code, argv, log = closed_loop_run(name)
    assert code == 0, log[-3000:]
    folder = Path(argv[argv.index("--out") + 1])
    m = json.loads((folder / "metrics.json").read_text())
    duration = 1.8 if name == "four-contacts" else 1.05
    assert m["fell"] is False and m["duration_s"] == pytest.approx(duration)
    assert m["joints_at_limit"] == {} and 0 < m["posture_rms_error_rad"] <= m["max_posture_error_rad"]
    assert "compiled in" in log  # the progress lines: compilation shown apart from the run
    # the summary, not the experiment's whole metrics.json, and where the results are, last
    assert '"com_rms_error_m"' not in log and "CoM error RMS" in log
    assert "results in " in log and folder.name in log.split("results in ")[-1].splitlines()[0]
    import mujoco

    model = mujoco.MjModel.from_binary_path(str(folder / "scene.mjb"))
    n = round(duration * 100)
    with np.load(folder / "logs.npz") as z:
        logs = {k: z[k] for k in z.files}
    assert logs["qpos"].shape == (n, model.nq) and logs["foot_wrench_world"].shape == (n, 2, 6)
    assert np.all(logs["tsid_ok"])
    png = folder / "filmstrip.png"
    assert png.stat().st_size > 1000 and (folder / "rollout.gif").stat().st_size > 0
    assert (folder / f"{name.replace('-', '_')}.png").exists()
    rec = _run_record(folder)
    assert rec["options"]["duration"] == pytest.approx(duration) and rec["options"]["precision"] == "float64"
    assert {"metrics.json", "logs.npz", "filmstrip.png"} <= set(rec["outputs"])
    if name == "four-contacts":
        _check_four_contacts(m, logs, rec)


def _check_four_contacts(m, logs, rec):
    """The short four-contact run of the example, its forearms starting just above the table: the
    skin drives the FSM through S1, S2, one arm (or both in one step), S5; the arm normal forces
    approach f_d; the base does not move."""
    from experiments.four_contacts import fsm_visited

    visited = fsm_visited(logs["fsm"])
    assert visited in ([1, 2, 3, 5], [1, 2, 4, 5], [1, 2, 5]), visited
    assert m["fsm_states_visited"] == visited
    assert rec["options"]["start_elbow_delta"] == pytest.approx(-0.04)
    assert rec["options"]["posture_ramp"] == pytest.approx([0.2, 0.5])
    fn = logs["arm_wrench_world"][-20:, :, 2]  # last 0.2 s
    np.testing.assert_allclose(fn, m["arm_force_desired_N"], rtol=0.1)
    assert m["arm_force_desired_N"] == 2.0 and set(m["contact_times_s"]) == {"l", "r"}
    assert max(m["contact_times_s"].values()) + 1.0 < 1.8  # a regulated window (from 1 s after contact)
    assert 0 < m["arm_force_rel_error"] < 0.1 and m["feet_cop_shift_m"] < 0.01
    h = logs["base_height"]
    assert np.max(np.abs(h - h[0])) < 0.01


def test_render_replays_qpos(tmp_path):
    """A saved rollout whose arm moves: the filmstrip's panels differ below their captions, the
    GIF has its frames, and a folder without qpos is refused with a one-line error."""
    from PIL import Image

    code, argv, log = closed_loop_run("double-support")
    assert code == 0, log[-3000:]
    src = Path(argv[argv.index("--out") + 1])
    import mujoco

    model = mujoco.MjModel.from_binary_path(str(src / "scene.mjb"))
    with np.load(src / "logs.npz") as z:
        logs = {k: z[k] for k in z.files}
    j = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "r_shoulder_pitch")]
    logs["qpos"][:, j] += np.linspace(0.0, -1.2, len(logs["qpos"]))
    (tmp_path / "scene.mjb").write_bytes((src / "scene.mjb").read_bytes())
    np.savez(tmp_path / "logs.npz", **logs)
    code, out, err = call("render", tmp_path, "--frames", "3", "--gif-frames", "3", "--width", "160", "--height",
                          "200")
    assert code == 0, err
    img = np.asarray(Image.open(tmp_path / "filmstrip.png").convert("RGB"))
    assert img.shape[1] == 3 * 160 and img.std() > 5
    panels = [img[20:200, 160 * k:160 * (k + 1)].astype(int) for k in range(3)]  # below the captions
    assert np.abs(panels[0] - panels[2]).mean() > 0.5
    assert Image.open(tmp_path / "rollout.gif").n_frames == 3
    del logs["qpos"]
    np.savez(tmp_path / "logs.npz", **logs)
    code, out, err = call("render", tmp_path)
    assert code == cli.EXIT_INPUT and "qpos" in err and len(err.strip().splitlines()) == 1


# --- bad input -----------------------------------------------------------------------------------------

def _bad_cases(tmp):
    (tmp / "file").write_text("x")
    return [
        (["models", "inspect", "--robot", "NoSuchRobot"], cli.EXIT_INPUT, "unknown robot"),
        (["run", "double-support", "--robot", "NoSuchRobot", "--out", tmp / "a"], cli.EXIT_INPUT, "unknown robot"),
        (["run", "double-support", "--robot", tmp / "missing.xml", "--out", tmp / "a"], cli.EXIT_INPUT, "not found"),
        (["identify", "inertial", "--data", tmp / "none.npz", "--robot", "iCubGazeboV2_5", "--out", tmp / "p.json"],
         cli.EXIT_INPUT, "dataset not found"),
        (["identify", "inertial", "--data", tmp / "file", "--robot", "iCubGazeboV2_5", "--out", tmp / "p.json"],
         cli.EXIT_INPUT, "not a readable .npz"),
        (["identify", "motors", "--log", tmp / "none.npz", "--robot", "iCubGazeboV2_5", "--out", tmp / "p.json"],
         cli.EXIT_INPUT, "motor log not found"),
        (["run", "double-support", "--out", tmp / "file" / "sub"], cli.EXIT_ENV, "output folder"),
        (["run", "counterexample", "--out", tmp / "file"], cli.EXIT_ENV, "not a folder"),
        (["run", "double-support", "--motor-params", tmp / "file", "--out", tmp / "a"], cli.EXIT_USAGE,
         "--actuation motor"),
        (["run", "four-contacts", "--precision", "float32", "--out", tmp / "a"], cli.EXIT_USAGE, "float64"),
        (["run", "double-support", "--batch", "0", "--out", tmp / "a"], cli.EXIT_USAGE, "--batch"),
        (["run", "double-support", "--duration", "0.5", "--out", tmp / "a"], cli.EXIT_USAGE, "settling time 1 s"),
        (["run", "actuation-study", "--duration", "1", "--out", tmp / "a"], cli.EXIT_USAGE, "settling time 1 s"),
        (["run", "four-contacts", "--posture-ramp", "0.2", "0", "--out", tmp / "a"], cli.EXIT_USAGE, "LENGTH > 0"),
        (["run", "four-contacts", "--start-elbow-delta", "nan", "--out", tmp / "a"], cli.EXIT_USAGE,
         "--start-elbow-delta"),
        (["run", "double-support", "--duration", "-1", "--out", tmp / "a"], cli.EXIT_USAGE, "--duration"),
        (["run", "double-support", "--qp-weight", "internal_force_reg=1e-2", "--out", tmp / "a"], cli.EXIT_USAGE,
         "needs --controller qp"),
        (["run", "four-contacts", "--controller", "qp", "--qp-weight", "internal=1", "--out", tmp / "a"],
         cli.EXIT_USAGE, "NAME one of momentum"),
        (["run", "double-support", "--controller", "qp", "--qp-weight", "force_reg=0", "--out", tmp / "a"],
         cli.EXIT_USAGE, "force_reg must be finite and > 0"),
        (["run", "double-support", "--controller", "qp", "--qp-weight", "internal_force_reg=nan", "--out",
          tmp / "a"], cli.EXIT_USAGE, "internal_force_reg must be finite and >= 0"),
        (["run", "double-support", "--qp-iters", "10", "--out", tmp / "a"], cli.EXIT_USAGE,
         "--qp-iters sets the QP controller's iterations: it needs --controller qp"),
        (["run", "four-contacts", "--controller", "qp", "--qp-iters", "0", "--out", tmp / "a"], cli.EXIT_USAGE,
         "--qp-iters must be a positive number"),
        (["run", "double-support", "--qp-joint-limits", "0.1", "--out", tmp / "a"], cli.EXIT_USAGE,
         "--qp-joint-limits bounds the QP controller's accelerations: it needs --controller qp"),
        (["run", "double-support", "--controller", "qp", "--qp-joint-limits", "0", "--out", tmp / "a"],
         cli.EXIT_USAGE, "--qp-joint-limits must be a horizon > 0"),
        (["run", "double-support", "--knee-bend", "-0.6", "--out", tmp / "a"], cli.EXIT_USAGE, "--knee-bend -0.6"),
        (["run", "double-support", "--knee-bend", "1.0", "--out", tmp / "a"], cli.EXIT_USAGE, "l_ankle_pitch"),
        (["run", "double-support", "--posture-kp", "0", "--out", tmp / "a"], cli.EXIT_USAGE,
         "--posture-kp must be a finite stiffness > 0"),
        (["run", "four-contacts", "--posture-kp", "inf", "--out", tmp / "a"], cli.EXIT_USAGE,
         "--posture-kp must be a finite stiffness > 0"),
        (["run", "double-support", "--no-such-option"], cli.EXIT_USAGE, "unrecognized"),
        (["bench", "dynamics", "--batch", "0", "--out", tmp / "a"], cli.EXIT_USAGE, "--batch"),
        (["bench", "loop-components", "--cases", "plant_step,svd_7x7", "--out", tmp / "a"], cli.EXIT_USAGE,
         "svd_7x7 select no case"),
        (["render", tmp], cli.EXIT_INPUT, "scene.mjb is missing"),
        (["identify"], cli.EXIT_USAGE, "give one of"),
        (["run", "double-support", "--device", "gpu", "--out", tmp / "a"], cli.EXIT_ENV, "--device gpu"),
    ]


def test_bad_input_one_line_error_and_exit_code(tmp_path):
    for argv, want, text in _bad_cases(tmp_path):
        code, out, err = call(*argv)
        assert code == want, (argv, code, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and text in lines[0], (argv, err)
        assert "Traceback" not in err + out
    assert not (tmp_path / "p.json").exists() and not (tmp_path / "a").exists()


def test_bad_input_in_a_real_process_has_no_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "wbc_jax_cli", "identify", "inertial", "--data", str(tmp_path / "x.npz"),
                        "--robot", "iCubGazeboV2_5", "--out", str(tmp_path / "p.json")], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == cli.EXIT_INPUT and r.stderr.strip().splitlines() == [
        f"error: dataset not found: {tmp_path / 'x.npz'}"]
    import jax

    if jax.default_backend() == "cpu":  # a fresh process asked for a GPU it does not have
        r = subprocess.run([sys.executable, "-m", "wbc_jax_cli", "run", "double-support", "--device", "gpu", "--out",
                            str(tmp_path / "a")], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
        assert r.returncode == cli.EXIT_ENV and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert r.stderr.startswith("error: --device gpu: no GPU here") and not (tmp_path / "a").exists()


def test_sweep_without_its_module_is_a_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "experiments.sweep", None)  # an installation without the module
    code, out, err = call("sweep", "--design", "default", "--size", "2", "--out", tmp_path / "s")
    assert code == cli.EXIT_ENV and err.strip().splitlines() == [
        "error: wbc-jax sweep: this installation has no experiments.sweep module"]


# --- notebooks -----------------------------------------------------------------------------------------

NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_notebooks_are_stored_without_outputs():
    assert len(NOTEBOOKS) == 5
    for p in NOTEBOOKS:
        nb = json.loads(p.read_text())
        for c in nb["cells"]:
            if c["cell_type"] == "code":
                assert c.get("outputs") == [] and c.get("execution_count") is None, p.name


@pytest.mark.parametrize("path", [p for p in NOTEBOOKS if "sweep" not in p.stem and "counterexample" not in p.stem],
                         ids=lambda p: p.stem)
def test_notebook_runs(path, monkeypatch):
    """Each notebook at reduced size on the examples' results (the counterexample's and the sweep
    study's run in tests/contacts/test_counterexample.py and tests/experiments/test_sweep.py)."""
    if "paper" in path.stem:
        for name in ("double-support", "four-contacts"):
            code, _, log = closed_loop_run(name)
            assert code == 0, log[-3000:]
    if "identification" in path.stem:
        assert job("identify")[0] == 0
    run_notebook(path, SHARED, monkeypatch)
