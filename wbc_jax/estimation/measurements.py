"""F/T measurements: conventions, conversion from MuJoCo, validation, and an IMU front end."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax.errors import ShapeError, WbcError


class MeasurementError(WbcError, ValueError):
    """A measurement array has the wrong shape or non-finite entries."""


def ft_from_mujoco(robot, mj_data) -> np.ndarray:
    """(n_ft, 6) F/T readings in ``robot.ft_sensor_names`` order from MuJoCo sensor data.

    ``mj_data`` is a ``mujoco.MjData`` of ``robot.mj_model`` (or any object with a
    ``sensordata`` array, e.g. ``mjx.Data``). MuJoCo's force/torque sensors give the wrench
    the parent side exerts on the child side at the sensor site, site axes; each row is
    multiplied by :attr:`wbc_jax.robot.FTSensor.sign` so it follows the URDF's
    ``measure_direction`` (iCub: ``child_to_parent``). Works on batched ``sensordata``.
    """
    sd = mj_data.sensordata
    xp = jnp if isinstance(sd, jax.Array) else np
    rows = [s.sign * xp.concatenate([sd[..., s.force_adr:s.force_adr + 3], sd[..., s.torque_adr:s.torque_adr + 3]], -1)
            for s in robot.ft_sensors]
    return xp.stack(rows, -2)


def check_ft_measurements(robot, ft):
    """Shape check (static) and, for concrete arrays, a finiteness check naming the sensor."""
    ft = jnp.asarray(ft)
    n = len(robot.ft_sensors)
    if ft.shape != (n, 6):
        raise ShapeError(f"ft_measurements must have shape ({n}, 6), rows {list(robot.ft_sensor_names)}; got {ft.shape}")
    try:
        arr = np.asarray(ft)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return ft
    bad = ~np.all(np.isfinite(arr), axis=1)
    if bad.any():
        names = [robot.ft_sensor_names[i] for i in np.nonzero(bad)[0]]
        raise MeasurementError(f"non-finite F/T measurement for sensor(s) {names}")
    return ft


def kinematics_from_imu(robot, imu_frame: str, orientation, gyro, gyro_rate, proper_acceleration,
                        joint_positions, joint_velocities, joint_accelerations):
    """``(state, accelerations)`` for the estimators from an IMU and the joint encoders.

    The sub-tree Newton-Euler sums do not depend on where the robot is nor on a uniform
    translation velocity, so the base position and linear velocity are set to zero and only
    what an IMU on the base gives is used.

    Args:
      imu_frame: a frame rigidly attached to the base body (e.g. ``"root_link_ems_gyro_eb5"``).
      orientation: (4,) wxyz world orientation of the IMU frame (the IMU's attitude filter).
      gyro: (3,) angular velocity, IMU axes. gyro_rate: (3,) its time derivative, IMU axes.
      proper_acceleration: (3,) accelerometer reading (acceleration minus gravity), IMU axes.
      joint_*: (n,) encoder positions, velocities and accelerations.
    """
    from wbc_jax.robot.state import RobotState
    from wbc_jax.spatial.rotation import quat_normalize, quat_to_matrix

    info = robot.info
    fid = robot.frame_id(imu_frame)
    if int(info.frame_body[fid]) != info.root_body:
        raise ShapeError(f"IMU frame {imu_frame!r} is not on the base body")
    B_R_I = jnp.asarray(info.frame_rot[fid])
    B_p_I = jnp.asarray(info.frame_pos[fid])
    W_R_I = quat_to_matrix(quat_normalize(jnp.asarray(orientation)))
    W_R_B = W_R_I @ B_R_I.T
    w = W_R_I @ gyro
    alpha = W_R_I @ gyro_rate
    g = robot.mjx_model.opt.gravity.astype(w.dtype)
    a_imu = W_R_I @ proper_acceleration + g
    r = W_R_B @ B_p_I  # base origin -> IMU, world axes
    a_base = a_imu - jnp.cross(alpha, r) - jnp.cross(w, jnp.cross(w, r))
    # base quaternion from W_R_B (traceable)
    quat = _matrix_to_quat(W_R_B)
    dtype = w.dtype
    state = RobotState(jnp.zeros(3, dtype), quat, jnp.asarray(joint_positions, dtype),
                       jnp.concatenate([jnp.zeros(3, dtype), w]), jnp.asarray(joint_velocities, dtype))
    acc = jnp.concatenate([a_base, alpha, jnp.asarray(joint_accelerations, dtype)])
    return state, acc


def _matrix_to_quat(R):
    """Traceable rotation matrix -> wxyz quaternion (Shepperd's method, all branches safe)."""
    t = jnp.trace(R)
    cands = jnp.stack([
        jnp.array([1 + t, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]),
        jnp.array([R[2, 1] - R[1, 2], 1 + R[0, 0] - R[1, 1] - R[2, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]),
        jnp.array([R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1 - R[0, 0] + R[1, 1] - R[2, 2], R[1, 2] + R[2, 1]]),
        jnp.array([R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 - R[0, 0] - R[1, 1] + R[2, 2]]),
    ])
    k = jnp.argmax(jnp.array([t, R[0, 0], R[1, 1], R[2, 2]]))
    q = cands[k]
    q = q / jnp.linalg.norm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)
