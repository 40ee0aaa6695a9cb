"""Bad controller input is caught when the loop is built.

Where the closed loop itself is tested: batches of rollouts against single rollouts, over
controller gains, model errors and noise (tests/test_sweep.py: every rollout of a sharded,
chunked sweep against the same rollout alone); lanes of a vmapped batch independent of each
other, the motors, the estimator and the fallbacks in the loop (tests/test_closed_loop_actuation.py);
the two experiments of the paper, the four-contact FSM and the arm-force regulation
(tests/test_cli.py, the `run double-support` and `run four-contacts` examples)."""

import numpy as np
import pytest

import wbc_jax
from wbc_jax.control import ControlError, MomentumGains, check_task_set
from wbc_jax.errors import ShapeError


@pytest.fixture(scope="module")
def robot():
    return wbc_jax.load_robot("iCubGazeboV2_5", scene="flat")


def test_bad_controller_input_is_caught_at_build_time(robot):
    with pytest.raises(ShapeError, match="kp_com"):
        MomentumGains.create(kp_com=np.ones(4), kd_momentum=np.ones(6))
    with pytest.raises(ControlError, match="S3"):
        check_task_set({"left_foot": "l_sole_contact", "right_foot": "r_sole_contact"}, robot)
