"""The PAL TALOS (example-robot-data ``talos_reduced.urdf``) against Pinocchio built from the same URDF.

wbc_jax loads the URDF through the model generator (fixed joints fused, every link a site, a
free joint on ``base_link``); Pinocchio builds it with a free-flyer root joint
(``buildModelFromUrdf(path, JointModelFreeFlyer())``). The two differ only in conventions,
mapped here explicitly:

* configuration: wbc_jax quaternion ``wxyz``, Pinocchio ``q[3:7] = xyzw``; joints matched by
  name (wbc_jax ``robot.joint_names`` order vs Pinocchio's depth-first order, legs first);
* velocity: wbc_jax's mixed ``nu = [v_B; omega_B; qdot]`` (world axes) vs Pinocchio's
  ``v = [R^T v_B; R^T omega_B; qdot]`` (base-local axes): ``v = S nu`` with
  ``S = blkdiag(R^T, R^T, P)`` (``P`` the permutation of the joints). Then ``M = S^T M_pin S``,
  ``J = J_pin S``, ``A_G = A_G,pin S``;
* bias forces: ``S`` depends on the state. ``d/dt (R^T omega_B) = R^T omegadot_B`` (the
  angular block adds no acceleration) but ``d/dt (R^T v_B) = R^T vdot_B - (R^T omega_B) x
  (R^T v_B)``, so zero mixed acceleration is the Pinocchio acceleration
  ``a0 = Sdot nu = [-omega_l x v_l; 0; 0]`` (zero *classical* base acceleration), and
  ``h = S^T rnea(q, v, a0)``, not ``S^T nonLinearEffects(q, v)``. The same ``a0`` gives the
  centroidal bias (``dhg``) and the frames' classical bias accelerations.
"""

import importlib.util
from pathlib import Path

import jax
import mujoco
import numpy as np
import pinocchio as pin  # the reference of this file (PyPI package 'pin', a test dependency)
import pytest

import wbc_jax
from tests.conftest import assert_rel, random_state

# Frames compared: the soles (contact frames), the wrist F/T links, the gripper bases (hand
# contact), and two deep fixed-joint frames (IMU, camera optical frame: rotations in the chain).
FRAMES = ("left_sole_link", "right_sole_link", "wrist_left_ft_link", "wrist_right_ft_link",
          "gripper_left_base_link", "gripper_right_base_link", "imu_link", "rgbd_optical_frame")
N_STATES = 3
RTOL = 1e-9


def _talos_urdf() -> Path:
    spec = importlib.util.find_spec("cmeel")
    if spec is None:
        pytest.fail("example-robot-data (a test dependency) is not installed")
    root = Path(spec.origin).parent.parent / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
    return root / "talos_data" / "robots" / "talos_reduced.urdf"


@pytest.fixture(scope="module")
def talos():
    return wbc_jax.load_robot(_talos_urdf())


@pytest.fixture(scope="module")
def pin_model():
    return pin.buildModelFromUrdf(str(_talos_urdf()), pin.JointModelFreeFlyer())


def _quantities(robot, state):
    """Every compared quantity from one evaluation of the stages (one compilation; the internal
    functions the public ones wrap, as ``tests.conftest.evaluate``)."""
    from wbc_jax.dynamics import _stages as S, centroidal as C, frames as F, rigid_body as RB

    st = S.stages(robot, state)
    A, com = C._cmm(robot, st)
    out = {"M": RB._mass_matrix(robot, st), "h": RB._rne(robot, st), "mass": C.total_mass(robot), "com": com,
           "A_G": A, "hG": A @ state.generalized_velocity(), "hG_bias": C._centroidal_bias(robot, st), "frames": {}}
    for f in FRAMES:
        fid = robot.frame_id(f)
        pos, rot, _ = S.point_kinematics(robot, st, fid)
        out["frames"][f] = (pos, rot, F._frame_jacobian(robot, st, fid), F._frame_bias_acceleration(robot, st, fid))
    return out


quantities = jax.jit(_quantities)  # one compilation for the module (one robot, one state shape)


def _to_pinocchio(robot, model, state):
    """``(q, v, S, a0)``: Pinocchio configuration and velocity of a wbc_jax state, ``v = S nu``,
    and the Pinocchio acceleration of zero mixed acceleration ``a0 = Sdot nu``."""
    quat = np.asarray(state.base_quaternion, dtype=float)
    quat = quat / np.linalg.norm(quat)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quat)  # (NumPy, not the eager JAX of RobotState.base_rotation: no compilation)
    R = R.reshape(3, 3)
    q = np.zeros(model.nq)
    q[:3], q[3:7] = np.asarray(state.base_position), [quat[1], quat[2], quat[3], quat[0]]
    S = np.zeros((model.nv, robot.nv))
    S[:3, :3] = S[3:6, 3:6] = R.T
    qj = np.asarray(state.joint_positions)
    for k, name in enumerate(robot.joint_names):
        joint = model.joints[model.getJointId(name)]
        assert joint.nq == joint.nv == 1, name  # revolute (a continuous joint would have nq = 2)
        q[joint.idx_q] = qj[k]
        S[joint.idx_v, 6 + k] = 1.0
    v = S @ np.concatenate([np.asarray(state.base_velocity), np.asarray(state.joint_velocities)])
    a0 = np.zeros(model.nv)
    a0[:3] = -np.cross(v[3:6], v[:3])
    return q, v, S, a0


@pytest.fixture(scope="module")
def cases(talos, pin_model):
    rng = np.random.default_rng(7)
    out = []
    for _ in range(N_STATES):
        s = random_state(talos, rng)
        out.append((s, jax.tree.map(np.asarray, quantities(talos, s))))
    return out


def test_same_joints_and_frames(talos, pin_model):
    movable = list(pin_model.names[2:])  # after "universe" and the free flyer "root_joint"
    assert sorted(talos.joint_names) == sorted(movable) and talos.n_joints == 32 and talos.nv == pin_model.nv
    # every URDF link is a frame of both models (Pinocchio's BODY frames)
    bodies = {f.name for f in pin_model.frames if f.type == pin.FrameType.BODY}
    assert bodies <= set(talos.frame_names)


def test_total_mass_and_com(talos, pin_model, cases):
    data = pin_model.createData()
    for s, r in cases:
        q, _, _, _ = _to_pinocchio(talos, pin_model, s)
        assert_rel(r["mass"], pin.computeTotalMass(pin_model), 1e-12)
        assert_rel(r["com"], pin.centerOfMass(pin_model, data, q), RTOL)


def test_mass_matrix(talos, pin_model, cases):
    data = pin_model.createData()
    for s, r in cases:
        q, _, S, _ = _to_pinocchio(talos, pin_model, s)
        M = pin.crba(pin_model, data, q)
        M = np.triu(M) + np.triu(M, 1).T  # (Pinocchio 2 filled only the upper triangle; 4 fills both)
        assert_rel(r["M"], S.T @ M @ S, RTOL)


def test_bias_forces(talos, pin_model, cases):
    data = pin_model.createData()
    for s, r in cases:
        q, v, S, a0 = _to_pinocchio(talos, pin_model, s)
        assert_rel(r["h"], S.T @ pin.rnea(pin_model, data, q, v, a0), RTOL)
        # (the velocity-dependent correction is not negligible: Pinocchio's nonLinearEffects,
        # mapped without it, is a different vector)
        naive = S.T @ pin.nonLinearEffects(pin_model, data, q, v)
        assert np.abs(naive - r["h"]).max() > 1e-3 * np.abs(r["h"]).max()


def test_centroidal_momentum(talos, pin_model, cases):
    data = pin_model.createData()
    for s, r in cases:
        q, v, S, a0 = _to_pinocchio(talos, pin_model, s)
        A = pin.ccrba(pin_model, data, q, v)
        assert_rel(r["A_G"], A @ S, RTOL)
        assert_rel(r["hG"], data.hg.vector, RTOL)
        pin.computeCentroidalMomentumTimeVariation(pin_model, data, q, v, a0)
        assert_rel(r["hG_bias"], data.dhg.vector, RTOL)


def test_frame_poses_jacobians_and_bias_accelerations(talos, pin_model, cases):
    data = pin_model.createData()
    LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    for s, r in cases:
        q, v, S, a0 = _to_pinocchio(talos, pin_model, s)
        pin.forwardKinematics(pin_model, data, q, v, a0)
        pin.computeJointJacobians(pin_model, data, q)
        pin.updateFramePlacements(pin_model, data)
        for f, (pos, rot, J, Jdnu) in r["frames"].items():
            fid = pin_model.getFrameId(f)
            assert fid < len(pin_model.frames), f
            assert_rel(pos, data.oMf[fid].translation, 1e-12, atol_scale=1.0)
            assert_rel(rot, data.oMf[fid].rotation, 1e-12, atol_scale=1.0)
            assert_rel(J, pin.getFrameJacobian(pin_model, data, fid, LWA) @ S, RTOL)
            assert_rel(Jdnu, pin.getFrameClassicalAcceleration(pin_model, data, fid, LWA).vector, RTOL)


def test_srdf_rotor_inertia_is_what_the_urdf_model_lacks(talos, pin_model, cases):
    """talos.srdf ``<rotor_params>`` (rotor inertia 1e-5, gear ratio 100 on every joint but the
    grippers) is inertia the URDF does not have: Pinocchio loading it (``loadRotorParameters``)
    adds ``armature = 1e-5 * 100**2 = 0.1 kg m^2`` to those joints' diagonal of M, and nothing
    else. The generated model has none (MuJoCo ``dof_armature`` 0): the SRDF is not read."""
    srdf = _talos_urdf().parent.parent / "srdf" / "talos.srdf"
    with_rotors = pin.buildModelFromUrdf(str(_talos_urdf()), pin.JointModelFreeFlyer())
    pin.loadRotorParameters(with_rotors, str(srdf), False)
    s, r = cases[0]
    q, _, S, _ = _to_pinocchio(talos, pin_model, s)
    M = pin.crba(with_rotors, with_rotors.createData(), q)
    M = np.triu(M) + np.triu(M, 1).T
    armature = np.zeros(talos.nv)
    for k, name in enumerate(talos.joint_names):
        armature[6 + k] = 0.0 if name.startswith("gripper_") else 0.1
    assert_rel(S.T @ np.diag(with_rotors.armature) @ S, np.diag(armature), 1e-12)
    assert_rel(r["M"] + np.diag(armature), S.T @ M @ S, RTOL)
    assert not talos.mj_model.dof_armature.any()
