import os
from pathlib import Path

# Four host devices, so that the sweeps shard over a mesh of several devices in-process and in the
# subprocesses of the tests (which inherit the environment and so compile the same programs);
# everything else runs on the first device. One thread each: the 2-core machine runs 2 workers.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4 --xla_cpu_multi_thread_eigen=false "
                      "intra_op_parallelism_threads=1")
# One persistent compilation cache for the test session: the xdist workers and every example they
# start in a subprocess (which inherit the environment) share their compiled programs.
os.environ.setdefault("WBC_JAX_TEST_JAX_CACHE", str(Path(__file__).resolve().parent.parent / ".pytest_cache"
                                                     / "jax_compilation"))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ["WBC_JAX_TEST_JAX_CACHE"])
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
# The suite's programs run once, on tiny inputs, so compiling them costs far more than running them.
# JAX's switch jax_disable_most_optimizations skips most of XLA's optimization (LLVM at -O0, no
# expensive passes): about 40 % less compilation in the suite (subprocesses and notebook kernels
# inherit it). Set it to 0 to test the optimized programs.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import contextlib  # noqa: E402
import importlib.util  # noqa: E402
import io  # noqa: E402

if importlib.util.find_spec("warp") is not None:
    # MuJoCo Warp's kernels, compiled for the CPU by the tests (once per machine, cached by
    # Warp): without backward kernels (the tests differentiate no Warp step) and at LLVM -O0,
    # half the compilation (about 30 s instead of 58 s on a 2-core machine)
    import warp  # noqa: E402

    warp.config.enable_backward = False
    warp.config.optimization_level = 0

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

import wbc_jax  # noqa: E402
from wbc_jax import RobotState  # noqa: E402


@pytest.fixture(scope="session")
def icub():
    return wbc_jax.load_robot("iCubGazeboV2_5")


def random_state(robot, rng, base_speed=1.0, joint_speed=1.0):
    """A random state: joint angles within limits, random base rotation and velocities."""
    m = robot.mj_model
    lo, hi = [], []
    for name in robot.joint_names:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        if m.jnt_limited[j]:
            lo.append(m.jnt_range[j, 0]), hi.append(m.jnt_range[j, 1])
        else:
            lo.append(-np.pi), hi.append(np.pi)
    q = rng.uniform(lo, hi)
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    return RobotState(
        base_position=rng.normal(size=3), base_quaternion=quat, joint_positions=q,
        base_velocity=base_speed * rng.normal(size=6), joint_velocities=joint_speed * rng.normal(size=robot.n_joints),
    )


def mj_data_at(robot, state):
    m = robot.mj_model
    d = mujoco.MjData(m)
    qpos, qvel = state.to_mujoco(robot)
    d.qpos[:], d.qvel[:] = np.asarray(qpos), np.asarray(qvel)
    mujoco.mj_forward(m, d)
    return d


def mixed_T(robot, state):
    """Tinv with nu_mujoco = Tinv @ nu_mixed."""
    T = np.eye(robot.nv)
    if robot.floating_base:
        T[3:6, 3:6] = np.asarray(state.base_rotation).T
    return T


def assert_rel(actual, expected, rtol, atol_scale=1e-12):
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    err = np.max(np.abs(actual - expected))
    scale = np.max(np.abs(expected)) + atol_scale
    assert err <= rtol * scale, f"max error {err:.3e} > {rtol:g} x {scale:.3e}"


FRAMES = ("l_sole", "r_sole", "r_hand", "chest", "l_sole_contact")


def _evaluate(robot, state, nudot):
    """All dynamics quantities from one evaluation of the stages (one compilation).

    Uses the same internal functions the public ones wrap;
    ``test_public_functions_equal_shared_evaluation`` checks the wrappers.
    """
    from wbc_jax.dynamics import _stages as S, centroidal as C, frames as F, rigid_body as RB
    from wbc_jax.dynamics.regressor import regressor

    st = S.stages(robot, state)
    M = RB._mass_matrix(robot, st)
    h = RB._rne(robot, st)
    qacc = RB._qacc(robot, st, nudot)
    ID = RB._rne(robot, st, qacc)
    rhs = ID - h
    out = {"M": M, "h": h, "ID": ID, "Y": regressor(robot, state, nudot), "com": C._com(robot, st),
           "mass": C.total_mass(robot), "FD": jax.numpy.linalg.solve(M, rhs)}
    frames = [f for f in FRAMES if f in robot.frame_names] or list(robot.frame_names[:3])
    out["frames"] = {}
    for f in frames:
        fid = robot.frame_id(f)
        pos, rot, _ = S.point_kinematics(robot, st, fid)
        out["frames"][f] = (pos, rot, F._frame_jacobian(robot, st, fid), F._frame_bias_acceleration(robot, st, fid))
    if robot.floating_base:
        A, _ = C._cmm(robot, st)
        out.update(A_G=A, hG=A @ state.generalized_velocity(), Jcom=A[:3] / out["mass"],
                   hGdot_bias=C._centroidal_bias(robot, st))
    return out


evaluate = jax.jit(_evaluate)


class _Jitted:
    """``wbc_jax.dynamics`` functions, each compiled once per test session (frame names static)."""

    def __init__(self):
        self._cache = {}

    def __getattr__(self, name):
        from wbc_jax import dynamics

        if name not in self._cache:
            fn = getattr(dynamics, name)
            static = (2,) if name.startswith("frame_") else ()
            self._cache[name] = jax.jit(fn, static_argnums=static)
        return self._cache[name]


jitted = _Jitted()


def call_main(main, argv):
    """``(exit code, stdout, stderr)`` of a command-line ``main(argv)`` run in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def cli_example(*path) -> list:
    """The example of ``wbc-jax PATH --help`` (the line after ``example:``), as argv without
    ``wbc-jax``."""
    import shlex

    from wbc_jax_cli import main as cli

    code, out, err = call_main(cli.main, [*path, "--help"])
    assert code == 0, err
    lines = out.splitlines()
    cmd = lines[lines.index("example:") + 1].strip()
    assert (cmd + " ").startswith("wbc-jax " + " ".join(path) + " "), cmd
    return shlex.split(cmd)[1:]


def moved_results(argv, folder) -> list:
    """``argv`` with each argument that starts with ``results/`` moved under ``folder``."""
    return [f"{folder}/{a[len('results/'):]}" if a.startswith("results/") else a for a in argv]


def assert_run_record(folder, name="run.json"):
    """The ``run.json`` record a ``wbc-jax`` job leaves in ``folder``: exit 0, the command, the
    code and the environment; returns it."""
    import json

    doc = json.loads((Path(folder) / name).read_text())
    assert doc["exit_code"] == 0
    assert doc["command"]["prog"] == "wbc-jax" and doc["command"]["argv"]
    assert doc["code"]["package_version"] and "git_commit" in doc["code"]
    assert doc["environment"]["versions"]["jax"] and doc["environment"]["devices"]
    return doc


def run_notebook(path, results, monkeypatch):
    """Execute a notebook at reduced size (``WBC_JAX_NOTEBOOK_SMALL=1``) reading the ``wbc-jax``
    outputs under ``results``; fails on any cell's error."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    root = Path(__file__).resolve().parent.parent
    monkeypatch.setenv("WBC_JAX_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("WBC_JAX_RESULTS", str(results))
    monkeypatch.setenv("PYTHONPATH", str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
                            ).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors, errors[0].get("evalue")


# The order in which the test files are handed to the two workers (scripts/test.sh: ``-n 2 --dist
# loadfile --no-loadscope-reorder``; each file runs whole on one worker): the longest first, so
# that the last files to finish are short ones. test_cli.py leads (its slow examples run in its
# worker, one after the other), the rest by their CPU time on a 2-core machine (files not named
# here come last, in collection order).
FILE_ORDER = ("test_cli.py", "test_sweep.py", "test_identification.py", "test_stop_at_fall.py",
              "test_dynamics_identities.py", "test_closed_loop_actuation.py", "test_motor_fitting.py",
              "test_control.py", "test_controller.py", "test_talos_closed_loop.py", "test_estimation.py", "test_counterexample.py",
              "test_qp_tsid.py", "test_cli_studies.py", "test_layers.py", "test_docs.py", "test_talos_reference.py",
              "test_contacts.py", "test_qp.py", "test_warp_plant.py", "test_models.py", "test_errors.py",
              "test_dynamics_reference.py", "test_actuation.py", "test_sweep_engine.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(FILE_ORDER)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # (stable: each file keeps its order)
