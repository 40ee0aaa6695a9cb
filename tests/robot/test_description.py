"""The robot-description reader: the controller defaults, the crouch and the home posture are
checked against the URDF, and a wrong entry is a ModelError naming it."""

from pathlib import Path

import pytest

from wbc_jax.errors import ModelError, UnknownNameError
from wbc_jax.robot.description import check_against_urdf, find_description, read_description
from wbc_jax.robot.loading import controller_defaults
from wbc_jax.robot.urdf import parse_urdf

ICUB_TOML = Path(__file__).resolve().parents[2] / "models" / "icub.toml"


@pytest.fixture(scope="module")
def icub_urdf():
    return parse_urdf(find_description("iCubGazeboV2_5").urdf_path("iCubGazeboV2_5"))


def _edited(tmp_path, old, new):
    text = ICUB_TOML.read_text()
    assert old in text
    p = tmp_path / "robot.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_icub_description_gives_the_controller_defaults_and_the_crouch(icub_urdf, tmp_path):
    desc = read_description(ICUB_TOML)
    check_against_urdf(desc, icub_urdf)
    assert desc.controller == {"posture_kp": 300.0}
    assert desc.crouch == {"l_hip_pitch": 0.5, "r_hip_pitch": 0.5, "l_knee": -1.0, "r_knee": -1.0,
                           "l_ankle_pitch": -0.5, "r_ankle_pitch": -0.5}
    assert {j: desc.home[j] for j in desc.crouch} == {j: 0.4 * f for j, f in desc.crouch.items()}
    # read without building the robot, from a name, a URDF path and a generated MJCF
    assert controller_defaults("iCubGazeboV2_5") == {"posture_kp": 300.0}
    assert controller_defaults(icub_urdf.path) == {"posture_kp": 300.0}
    from wbc_jax.robot.generate import generate

    mjcf = tmp_path / "icub.xml"
    mjcf.write_text(generate("iCubGazeboV2_5", scene="none"))
    assert controller_defaults(mjcf) == {"posture_kp": 300.0}


@pytest.mark.parametrize("old, new, error, match", [
    ("posture_kp = 300.0", "posture_kp = 300.0\ncom_gain = 3.0", ModelError, r"\[controller\]: unknown key\(s\) \['com_gain'\]"),
    ("posture_kp = 300.0", "posture_kp = -1.0", ModelError, r"\[controller\].posture_kp: -1.0; a gain must be finite"),
    ("posture_kp = 300.0", "posture_kp = 'stiff'", ModelError, r"\[controller\].posture_kp: expected a number"),
    ("r_ankle_pitch = -0.5\n", "r_ankle_pitch = -0.5\nr_ankle_pitchh = 0.1\n", UnknownNameError,
     "crouch joint 'r_ankle_pitchh'"),
    ("l_knee = -0.4", "l_knee = 0.3", ModelError, r"home posture l_knee = 0.3 rad is outside the joint's range"),
])
def test_wrong_entries_are_named(icub_urdf, tmp_path, old, new, error, match):
    with pytest.raises(error, match=match):
        check_against_urdf(read_description(_edited(tmp_path, old, new)), icub_urdf)
