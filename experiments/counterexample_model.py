"""The planar four-body, two-foot system of Nori et al. 2015, Appendix B (Figure A1), as MJCF.

The paper's counterexample to the global CoP (GCoP) as a contact-stability criterion
(Section 2.3.3, Appendix B): two feet on flat ground joined by two links, three rotational
joints with torques ``(tau_1, tau_2, tau_3)``. Figure A1 itself is not part of the text we
have; the geometry below is the one that the paper's own equilibrium solution forces
(derivation in the notes at the end of this docstring).

Geometry (the paper's planar ``x``-``y`` plane is MuJoCo's ``x``-``z`` plane, ``z`` up):

* body 1, the **left foot**: a box of width ``foot_width`` (default ``2h``) and height ``h``,
  sole centre (contact frame ``Sigma_l``, site ``sole_l``) at ``x = -l`` on the ground;
* body 2, the **left link**: joint 1 ("left ankle") at the top centre of the left foot,
  ``(-l, h)``; the link rises by ``l`` to joint 2 and reaches the middle over a horizontal
  arm of length ``l``;
* joint 2 ("hip") at ``(0, h + l)``, between bodies 2 and 3;
* body 3, the **right link**, and body 4, the **right foot**: the mirror images; joint 3 at
  ``(l, h)``, right sole centre (``Sigma_r``, site ``sole_r``) at ``x = +l``.

Masses ``m1..m4`` are those of (A10)-(A11). Each foot's CoM is at the centre of its box;
each link's CoM is on the vertical through its ankle, at mid-height of the vertical segment
(a straight rod of mass ``m_i``, the horizontal arm massless). Only the horizontal CoM
positions enter the statics of Appendix B.2; the heights and inertias only shape the tipping
dynamics of B.3 (the paper's unnamed constants ``k, k_1..k_4``).

Planar motion by construction: the left foot is the root body, with a planar floating base
(``base_x``, ``base_z`` slides and the ``base_pitch`` hinge at the left sole centre), and all
three joints are hinges about the same axis, so ``nq = nv = 6``.

Sign conventions (Appendix B.3: "positive accelerations correspond to counter clock wise
rotations"): every hinge axis is ``-y``, so a positive angle is counter-clockwise in the
``x``-``z`` picture (``x`` right, ``z`` up), like the paper's ``x``-``y`` figure. The three
motors ``tau_1``, ``tau_2``, ``tau_3`` take the paper's joint torques: ``tau_1`` acts
counter-clockwise on the left link (and clockwise on the left foot), ``tau_2`` on the right
link (clockwise on the left link), ``tau_3`` counter-clockwise on the right link (clockwise
on the right foot). Joint 3's motor therefore has ``gear = -1``, since the right foot is the
child of joint 3 in the kinematic tree. The symmetric torques of Appendix B are
``ctrl = (tau, 0, -tau)``; with ``tau > 0`` they push both feet to tip inward.

The ground is a plane on a static body ``force_plate`` carrying the site ``plate`` at the
middle of the two feet, ``x = 0`` on the ground, with MuJoCo ``force``/``torque`` sensors
``plate_force``/``plate_torque``: a six-axis force plate under the whole system, from which
the GCoP (Section 2.3.1) of the simulated contact forces is read without touching the
simulator's contact internals.

Why this geometry (the paper's equations, (A10)-(A11) and the GCoP of B.2):

* ``tau_tot = tau_r + l f_r^y + tau_l - l f_l^y`` about the middle: the sole centres are at
  ``x = +l`` (right) and ``x = -l`` (left);
* ``f_2 = (tau/l, 0)`` for any masses: joint 2 is ``l`` above joints 1 and 3 (the horizontal
  force ``tau/l`` must balance the joint torque ``tau`` on each link) and each link's CoM is
  on the vertical through its ankle (otherwise gravity would add an arch thrust
  ``~ m_i g c_x / l`` at ``tau = 0``);
* ``tau_r = -tau (1 + h/l)``: the ankles are ``h`` above the soles (the force ``tau/l`` at
  height ``h + l``) and above the sole centres (no moment of the vertical ankle force);
* "surfaces in contact have width 2h (twice the foot height)": the foot is ``h`` high.

Then ``FRI_r = -tau (h + l) / (m l g / 2)`` with ``m = m1 + m2 + m3 + m4`` (the paper
assumes ``m1 + m2 = m3 + m4 = m_tot / 2``) and, with ``h = l/2``, the feet are stable iff
``|tau| <= m g l / 6``.
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET

import mujoco

from wbc_jax.robot.mjcf import ENV_COLLISION, ROBOT_COLLISION, to_string
from wbc_jax.errors import ModelError

GRAVITY = 9.81
BODY_NAMES = ("left_foot", "left_link", "right_link", "right_foot")  # bodies 1..4
JOINT_NAMES = ("joint_1", "joint_2", "joint_3")  # actuated, torques tau_1..tau_3
BASE_JOINT_NAMES = ("base_x", "base_z", "base_pitch")


@dataclasses.dataclass(frozen=True)
class CounterexampleParams:
    """Dimensions and masses of Figure A1 (SI units), and the plant's contact settings.

    ``h`` defaults to ``l / 2`` and ``foot_width`` to ``2 h``, the paper's choice in B.2
    ("surfaces in contact have width 2h ... h = l/2"), for which the bound is ``m g l / 6``.
    """

    l: float = 0.25  # link length: vertical rise from ankle to hip, half the distance between the soles
    h: float | None = None  # foot height (ankle height above the sole); default l / 2
    foot_width: float | None = None  # contact width along x; default 2 h
    foot_depth: float | None = None  # box depth along y (out of the plane); default foot_width
    m1: float = 1.0  # left foot
    m2: float = 2.0  # left link
    m3: float = 2.0  # right link
    m4: float = 1.0  # right foot
    gravity: float = GRAVITY
    friction: float = 1.0
    timestep: float = 0.001
    solref: tuple[float, float] = (0.004, 1.0)  # contact time constant (>= 2 timestep), damping ratio
    solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)

    def __post_init__(self):
        if self.h is None:
            object.__setattr__(self, "h", 0.5 * _number("l", self.l))
        if self.foot_width is None:
            object.__setattr__(self, "foot_width", 2.0 * _number("h", self.h))
        if self.foot_depth is None:
            object.__setattr__(self, "foot_depth", _number("foot_width", self.foot_width))
        for name in ("l", "h", "foot_width", "foot_depth", "m1", "m2", "m3", "m4", "gravity", "timestep"):
            v = _number(name, getattr(self, name))
            if not v > 0.0:
                raise ModelError(f"counterexample model: {name} must be positive and finite, got {v!r}")
        if not self.friction > 0.0:
            raise ModelError(f"counterexample model: friction must be positive, got {self.friction!r}")
        if len(self.solref) != 2 or not (self.solref[0] >= 2.0 * self.timestep and self.solref[1] > 0.0):
            raise ModelError(f"counterexample model: solref {self.solref!r} needs a time constant >= 2 timestep "
                             f"({2.0 * self.timestep:g} s) and a positive damping ratio")
        if len(self.solimp) != 3:
            raise ModelError(f"counterexample model: solimp must have 3 numbers, got {self.solimp!r}")

    @property
    def total_mass(self) -> float:
        """``m = m1 + m2 + m3 + m4``: the ``m`` of ``m g l / 6`` (Appendix B.2)."""
        return self.m1 + self.m2 + self.m3 + self.m4

    @property
    def tau_bound_formula(self) -> float:
        """The paper's bound ``m g l / 6`` (Appendix B.2; valid for ``h = l/2``, width ``2h``)."""
        return self.total_mass * self.gravity * self.l / 6.0

    @property
    def tau_bound_general(self) -> float:
        """The same bound for any ``h`` and width ``w``, from (A10): ``|FRI| = w/2`` at
        ``tau = (w/2) (m_half g) l / (l + h)`` with ``m_half = min(m1 + m2, m3 + m4)``."""
        m_half = min(self.m1 + self.m2, self.m3 + self.m4)
        return 0.5 * self.foot_width * m_half * self.gravity * self.l / (self.l + self.h)


def _number(name, v) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise ModelError(f"counterexample model: {name} must be a number, got {v!r}") from None
    if not math.isfinite(v):
        raise ModelError(f"counterexample model: {name} must be positive and finite, got {v!r}")
    return v


def _f(*v) -> str:
    return " ".join(repr(float(x)) for x in v)


def build_counterexample_mjcf(p: CounterexampleParams = CounterexampleParams()) -> ET.Element:
    """The MJCF tree of Figure A1 for parameters ``p`` (see the module docstring)."""
    if not isinstance(p, CounterexampleParams):
        raise ModelError(f"counterexample model: expected CounterexampleParams, got {type(p).__name__}")
    l, h, w, dep = p.l, p.h, p.foot_width, p.foot_depth
    rod_r = 0.04 * l  # visual radius of the links; the links do not collide

    mj = ET.Element("mujoco", model="nori2015_counterexample")
    ET.SubElement(mj, "compiler", angle="radian", inertiafromgeom="false", autolimits="true")
    ET.SubElement(mj, "option", timestep=repr(p.timestep), integrator="Euler", gravity=_f(0, 0, -p.gravity))
    default = ET.SubElement(mj, "default")
    ET.SubElement(default, "joint", axis="0 -1 0", damping="0", armature="0")
    ET.SubElement(default, "site", size=repr(0.02 * l))
    world = ET.SubElement(mj, "worldbody")

    plate = ET.SubElement(world, "body", name="force_plate", pos="0 0 0")
    ET.SubElement(plate, "geom", name="ground", type="plane", size=_f(4 * l, 2 * dep, 0.1),
                  friction=f"{p.friction} 0.005 0.0001", **ENV_COLLISION)
    ET.SubElement(plate, "site", name="plate", pos="0 0 0")

    def foot_inertial(body, mass):
        ET.SubElement(body, "inertial", pos=_f(0, 0, h / 2), mass=repr(mass),
                      diaginertia=_f(mass * (dep**2 + h**2) / 12, mass * (w**2 + h**2) / 12,
                                     mass * (w**2 + dep**2) / 12))

    def foot_geom(body, name):
        ET.SubElement(body, "geom", name=name, type="box", size=_f(w / 2, dep / 2, h / 2), pos=_f(0, 0, h / 2),
                      friction=f"{p.friction} 0.005 0.0001", solref=_f(*p.solref), solimp=_f(*p.solimp),
                      condim="3", **ROBOT_COLLISION)

    def link_inertial(body, mass, pos):
        rod = mass * l**2 / 12
        ET.SubElement(body, "inertial", pos=_f(*pos), mass=repr(mass),
                      diaginertia=_f(rod, rod, mass * rod_r**2 / 2))

    def visual(body, name, a, b):
        ET.SubElement(body, "geom", name=name, type="capsule", fromto=_f(*a, *b), size=repr(rod_r),
                      contype="0", conaffinity="0", group="1")

    # body 1: left foot, the root; body frame at the left sole centre (contact frame Sigma_l)
    b1 = ET.SubElement(world, "body", name="left_foot", pos=_f(-l, 0, 0))
    ET.SubElement(b1, "joint", name="base_x", type="slide", axis="1 0 0")
    ET.SubElement(b1, "joint", name="base_z", type="slide", axis="0 0 1")
    ET.SubElement(b1, "joint", name="base_pitch", type="hinge")
    foot_inertial(b1, p.m1)
    foot_geom(b1, "left_foot_box")
    ET.SubElement(b1, "site", name="sole_l", pos="0 0 0")
    # body 2: left link, frame at joint 1 (left ankle)
    b2 = ET.SubElement(b1, "body", name="left_link", pos=_f(0, 0, h))
    ET.SubElement(b2, "joint", name="joint_1", type="hinge")
    link_inertial(b2, p.m2, (0, 0, l / 2))
    visual(b2, "left_leg", (0, 0, 0), (0, 0, l))
    visual(b2, "left_arm", (0, 0, l), (l, 0, l))
    # body 3: right link, frame at joint 2 (hip)
    b3 = ET.SubElement(b2, "body", name="right_link", pos=_f(l, 0, l))
    ET.SubElement(b3, "joint", name="joint_2", type="hinge")
    link_inertial(b3, p.m3, (l, 0, -l / 2))
    visual(b3, "right_arm", (0, 0, 0), (l, 0, 0))
    visual(b3, "right_leg", (l, 0, 0), (l, 0, -l))
    # body 4: right foot, frame at the right sole centre (Sigma_r), joint 3 at its top centre
    b4 = ET.SubElement(b3, "body", name="right_foot", pos=_f(l, 0, -l - h))
    ET.SubElement(b4, "joint", name="joint_3", type="hinge", pos=_f(0, 0, h))
    foot_inertial(b4, p.m4)
    foot_geom(b4, "right_foot_box")
    ET.SubElement(b4, "site", name="sole_r", pos="0 0 0")

    sensor = ET.SubElement(mj, "sensor")
    ET.SubElement(sensor, "force", name="plate_force", site="plate")
    ET.SubElement(sensor, "torque", name="plate_torque", site="plate")

    act = ET.SubElement(mj, "actuator")
    for name, gear in zip(JOINT_NAMES, (1.0, 1.0, -1.0)):
        ET.SubElement(act, "motor", name=name, joint=name, gear=repr(gear))
    return mj


def counterexample_xml(p: CounterexampleParams = CounterexampleParams()) -> str:
    """MJCF text of :func:`build_counterexample_mjcf`."""
    return to_string(build_counterexample_mjcf(p))


def counterexample_model(p: CounterexampleParams = CounterexampleParams()) -> mujoco.MjModel:
    """Compiled ``MjModel`` of Figure A1; the zero posture (``qpos = 0``) has both feet flat on
    the ground, touching it (contact distance 0)."""
    try:
        return mujoco.MjModel.from_xml_string(counterexample_xml(p))
    except ValueError as e:  # MuJoCo's compiler error
        raise ModelError(f"counterexample model failed to compile: {e}") from e
