"""Actuation: motor model (eq. 3), torque control (eq. 4), coupled torso (eq. 5-6), motor plant.

Nori et al. 2015, §3.3.2-3.3.3. Modules:

* :mod:`~wbc_jax.actuation.motor`: :class:`MotorCoefficients` (kt, kvp, kvn, kcp, kcn per
  motor), eq. 3 (:func:`motor_voltage`) and its inverse (:func:`motor_torque`), nominal
  coefficients. Units (PWM duty, N m, rad/s) are documented there.
* :mod:`~wbc_jax.actuation.coupling`: :class:`Transmission` (``qdot = T thetadot``,
  ``tau_q = T^-T tau_theta``), the coupled groups of a robot's description
  (:func:`robot_transmission`) such as the iCub torso's differential (:func:`torso_coupling`).
* :mod:`~wbc_jax.actuation.torque_control`: eq. 4 with ``tanh`` smoothing, PI and anti-windup.
* :mod:`~wbc_jax.actuation.layer`: the actuation layers of a closed loop
  (:class:`ActuationLayer`: :class:`IdealActuation`, :class:`MotorActuation`; what they sense,
  :class:`ActuationInputs`), the controller-side command and the plant-side torque.
* :mod:`~wbc_jax.actuation.parameters`: versioned JSON parameter files.

Fitting the coefficients from logs lives in :mod:`identification.motors`.
"""

from wbc_jax.actuation.coupling import (MECHANISMS, CoupledGroup, CouplingError, Transmission,  # noqa: F401
                                        differential_group, robot_transmission, torso_coupling)
from wbc_jax.actuation.errors import (MissingMotorsError, ParameterFileError, RobotMismatchError,  # noqa: F401
                                      UnidentifiedCoefficientError)
from wbc_jax.actuation.layer import (ActuationInputs, ActuationLayer, IdealActuation, MotorActuation,  # noqa: F401
                                     actuation_command, ideal_actuation, make_motor_actuation, mjx_plant_actuation,
                                     plant_joint_torque, stable_plant_k_s, true_motor_coefficients)
from wbc_jax.actuation.motor import (COEFFICIENT_NAMES, MotorCoefficients,  # noqa: F401
                                     friction_voltage, motor_regressor, motor_torque, motor_voltage,
                                     nominal_coefficients, perturbed_coefficients, smooth_sign, step)
from wbc_jax.actuation.parameters import (FORMAT, FORMAT_VERSION, VOLTAGE_UNIT, load_motor_parameters,  # noqa: F401
                                          read_motor_parameters, save_motor_parameters)
from wbc_jax.actuation.torque_control import (TorqueControlGains, TorqueControlState,  # noqa: F401
                                              init_torque_control_state, torque_control_step)
