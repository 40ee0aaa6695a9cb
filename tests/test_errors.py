"""Bad input: a clear, typed error naming the culprit, or (inside jit) a flag and a safe fallback."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wbc_jax
from tests.conftest import jitted as D
from wbc_jax import RobotState, dynamics
from wbc_jax.errors import ModelError, NoFloatingBaseError, ShapeError, StateError, UnknownNameError
from wbc_jax.robot import state_is_valid


def test_missing_and_malformed_descriptions(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        wbc_jax.load_robot(tmp_path / "nope.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot>")
    with pytest.raises(ModelError, match="malformed XML"):
        wbc_jax.load_robot(bad)
    dangling = tmp_path / "dangling.urdf"
    dangling.write_text("<robot name='x'><link name='a'/><joint name='j' type='revolute'><parent link='a'/>"
                        "<child link='b'/><limit lower='0' upper='1'/></joint></robot>")
    with pytest.raises(ModelError, match="unknown link 'b'"):
        wbc_jax.load_robot(dangling)
    weird = tmp_path / "weird.urdf"
    weird.write_text("<robot name='x'><link name='a'/><link name='b'/><joint name='j' type='planar'>"
                     "<parent link='a'/><child link='b'/></joint></robot>")
    with pytest.raises(ModelError, match="unsupported type 'planar'"):
        wbc_jax.load_robot(weird)
    with pytest.raises(UnknownNameError, match="iCub robot 'iCubNowhere'"):
        wbc_jax.load_robot("iCubNowhere")
    with pytest.raises(UnknownNameError, match="joint to lock 'l_elbw'"):
        wbc_jax.load_robot("iCubGazeboV2_5", locked_joints=("l_elbw",))


def test_unknown_frame_and_joint_names(icub):
    s = RobotState.zero(icub)
    with pytest.raises(UnknownNameError, match="unknown frame 'l_foot_sole'"):
        dynamics.frame_jacobian(icub, s, "l_foot_sole")
    with pytest.raises(UnknownNameError, match="unknown joint 'knee'"):
        icub.joint_index("knee")
    with pytest.raises(UnknownNameError, match="unknown frame 'nowhere'"):
        dynamics.inverse_dynamics(icub, s, jnp.zeros(icub.nv), {"nowhere": jnp.zeros(6)})


def test_wrong_shapes_are_named(icub):
    s = RobotState.zero(icub)
    with pytest.raises(ShapeError, match=r"joint_positions must have shape \(32,\)"):
        dynamics.mass_matrix(icub, s.replace(joint_positions=jnp.zeros(31)))
    with pytest.raises(ShapeError, match=r"base_quaternion must have shape \(4,\)"):
        jax.jit(dynamics.bias_forces)(icub, s.replace(base_quaternion=jnp.zeros(3)))
    with pytest.raises(ShapeError, match=r"batch with jax.vmap"):
        dynamics.mass_matrix(icub, jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), s))
    with pytest.raises(ShapeError, match=r"accelerations must have shape \(38,\)"):
        dynamics.inverse_dynamics(icub, s, jnp.zeros(32))
    with pytest.raises(ShapeError, match=r"joint_torques must have shape \(32,\)"):
        dynamics.forward_dynamics(icub, s, jnp.zeros(38))
    with pytest.raises(ShapeError, match="external wrench at 'l_sole'"):
        dynamics.inverse_dynamics(icub, s, jnp.zeros(38), {"l_sole": jnp.zeros(3)})
    with pytest.raises(ShapeError, match=r"inertial parameters must have shape \(39, 10\)"):
        icub.with_inertial_parameters(jnp.zeros((39, 9)))


def test_quaternions_normalized_and_degenerate_ones_refused_or_flagged(icub):
    s = RobotState.zero(icub).replace(base_quaternion=jnp.array([2.0, 0.0, 0.0, 0.0]))
    assert np.allclose(D.mass_matrix(icub, s), D.mass_matrix(icub, RobotState.zero(icub)), atol=1e-12)
    bad = RobotState.zero(icub).replace(base_quaternion=jnp.zeros(4))
    with pytest.raises(StateError, match="non-zero finite"):
        bad.validate(icub)
    assert not bool(jax.jit(state_is_valid)(bad))
    assert bool(jax.jit(state_is_valid)(RobotState.zero(icub)))
    M = D.mass_matrix(icub, bad)  # inside jit: identity orientation, finite numbers
    assert np.all(np.isfinite(M))


def test_fixed_base_robot_refuses_centroidal_quantities():
    r = wbc_jax.load_robot("iCubGazeboV2_5", floating_base=False, scene="none")
    assert not r.floating_base and r.nv == 32
    s = RobotState.zero(r)
    with pytest.raises(NoFloatingBaseError, match="fixed base"):
        dynamics.centroidal_momentum_matrix(r, s)
    with pytest.raises(NoFloatingBaseError):
        dynamics.com_jacobian(r, s)
    assert dynamics.mass_matrix(r, s).shape == (32, 32)


FLOAT32_SCRIPT = r"""
import jax, jax.numpy as jnp, numpy as np, mujoco
assert not jax.config.jax_enable_x64
import wbc_jax
from wbc_jax import dynamics as D
r = wbc_jax.load_robot()
rng = np.random.default_rng(0)
q = rng.uniform(-0.3, 0.3, r.n_joints)
quat = rng.normal(size=4); quat /= np.linalg.norm(quat)
s = wbc_jax.RobotState(jnp.zeros(3), jnp.asarray(quat, jnp.float32), jnp.asarray(q, jnp.float32),
                       jnp.asarray(rng.normal(size=6), jnp.float32), jnp.asarray(rng.normal(size=32), jnp.float32))
out = jax.jit(lambda s: D.whole_body_bundle(r, s))(s)
grad = jax.jit(jax.grad(lambda pi: jnp.sum(D.bias_forces(r.with_inertial_parameters(pi), s))))(r.inertial_params)
assert out.M.dtype == jnp.float32 and grad.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(grad)))
m = r.mj_model; d = mujoco.MjData(m)
qpos, qvel = s.to_mujoco(r); d.qpos[:] = np.asarray(qpos, float); d.qvel[:] = np.asarray(qvel, float)
mujoco.mj_forward(m, d)
M = np.zeros((m.nv, m.nv)); mujoco.mj_fullM(m, d, M)
T = np.eye(m.nv); T[3:6, 3:6] = np.asarray(s.base_rotation, float).T
err = np.abs(np.asarray(out.M, float) - T.T @ M @ T).max() / np.abs(M).max()
errh = np.abs(np.asarray(out.h, float) - T.T @ d.qfrc_bias).max() / np.abs(d.qfrc_bias).max()
assert err < 1e-5 and errh < 1e-5, (err, errh)
print("float32 ok", err, errh)
"""


@pytest.mark.slow
def test_float32_without_x64():
    env = {"JAX_ENABLE_X64": "0", "JAX_PLATFORMS": "cpu"}
    import os

    res = subprocess.run([sys.executable, "-c", FLOAT32_SCRIPT], capture_output=True, text=True,
                         env={**os.environ, **env}, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "float32 ok" in res.stdout
