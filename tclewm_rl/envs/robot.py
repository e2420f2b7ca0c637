"""The robot: Kinova Jaco arm (as shipped in the dm_control wheel) with a two-finger parallel gripper.

The arm keeps dm_control's velocity actuators (``kv = 500``, the real velocity limits 36 deg/s for
joints 1-3 and 48 deg/s for joints 4-6, the datasheet peak torques), gains gravity compensation on
every arm/gripper body (the controller then only has to track velocities), and gets a gripper built
here from primitives: a palm and two slide fingers (0-4.5 cm each from the centre line, position
actuators kp 400 N/m limited to +-15 N, joint damping 10, friction-2.0 pads with ``condim 4``).
The three-finger Jaco hand is deliberately not used: it is unreliable for scripted grasping.

Frames: the gripper is built in the Jaco ``wristsite`` frame, whose +z axis points out of the wrist
(the approach axis); fingers slide along +-y. The tool point ``tcp`` sits between the pad centres.

Joint observation convention: joints 1, 4, 5 and 6 are continuous (they wrap). ``joint_pos`` reports
them as ``home + wrap(q - home)`` with ``wrap`` to ``(-pi, pi]``, so values stay bounded and the
discontinuity sits half a turn away from the home pose, far outside the workspace motions.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
from dm_control import mjcf
from dm_control.entities.manipulators.kinova import assets_path

ARM_JOINTS: tuple[str, ...] = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")
WRAPPING_JOINTS: tuple[str, ...] = ("joint_1", "joint_4", "joint_5", "joint_6")
LARGE_JOINT_MAX_VELOCITY = float(np.deg2rad(36.0))  # 0.628 rad/s, Kinova datasheet
SMALL_JOINT_MAX_VELOCITY = float(np.deg2rad(48.0))  # 0.838 rad/s
LARGE_JOINT_MAX_TORQUE = 30.5
SMALL_JOINT_MAX_TORQUE = 6.8
VELOCITY_GAIN = 500.0

FINGER_RANGE = (0.0, 0.045)  # opening of each finger from the centre line [m]
FINGER_KP = 400.0
FINGER_FORCE = 15.0
FINGER_DAMPING = 10.0
PAD_FRICTION = 2.0

# Gripper geometry in the wrist-site frame (+z = approach axis). Lengths in metres.
PALM_HALF = (0.030, 0.055, 0.020)
FINGER_BASE_Z = 0.045  # finger bodies start just below the palm
PAD_HALF = (0.010, 0.003, 0.015)  # x (width), y (thickness), z (length along the approach axis)
TCP_Z = 0.105  # tool point: centre of the pads
FINGERTIP_BELOW_TCP = 0.018  # how far the fingertips reach past the tool point

# "Ready" pose: tool point at (0.5, 0, 0.25), approach axis pointing down, fingers sliding along the
# world y axis, elbow up (found once by multi-start IK; tests/envs/test_robot.py checks it).
# Joints 1, 4-6 sit well away from the +-pi wrap of the joint_pos observation.
HOME_QPOS: tuple[float, ...] = (3.0196, 3.8591, 1.6751, -0.3044, 1.1219, 1.1444)


@dataclasses.dataclass(frozen=True)
class RobotNames:
    """Fully-qualified MuJoCo names of the robot parts after the robot is attached to the scene."""

    prefix: str = "jaco/"

    @property
    def arm_joints(self) -> tuple[str, ...]:
        return tuple(self.prefix + j for j in ARM_JOINTS)

    @property
    def arm_actuators(self) -> tuple[str, ...]:
        return tuple(self.prefix + j for j in ARM_JOINTS)

    @property
    def finger_joints(self) -> tuple[str, str]:
        return (self.prefix + "finger_left", self.prefix + "finger_right")

    @property
    def finger_actuators(self) -> tuple[str, str]:
        return (self.prefix + "finger_left", self.prefix + "finger_right")

    @property
    def tcp_site(self) -> str:
        return self.prefix + "tcp"

    @property
    def pad_geoms(self) -> tuple[str, str]:
        return (self.prefix + "pad_left", self.prefix + "pad_right")

    @property
    def wrist_camera(self) -> str:
        return self.prefix + "wrist"

    @property
    def hand_body(self) -> str:
        return self.prefix + "hand"


def build_robot(name: str = "jaco") -> mjcf.RootElement:
    """Build the Jaco arm + parallel gripper as an MJCF model ready to be attached to a scene.

    Returns the MJCF root; attach it with ``scene.attach(robot)``. All names get the prefix
    ``f"{name}/"`` once attached (see :class:`RobotNames`).

    Examples:
        >>> root = build_robot()
        >>> [a.name for a in root.find_all("actuator")][-2:]
        ['finger_left', 'finger_right']
    """
    root = mjcf.from_path(os.path.join(assets_path.KINOVA_ROOT, "jaco_arm.xml"))
    root.model = name
    for joint_name in ARM_JOINTS:
        joint = root.find("joint", joint_name)
        large = joint_name in ("joint_1", "joint_2", "joint_3")
        vmax = LARGE_JOINT_MAX_VELOCITY if large else SMALL_JOINT_MAX_VELOCITY
        tmax = LARGE_JOINT_MAX_TORQUE if large else SMALL_JOINT_MAX_TORQUE
        root.actuator.add(
            "velocity",
            name=joint_name,
            joint=joint,
            kv=VELOCITY_GAIN,
            ctrllimited=True,
            ctrlrange=(-vmax, vmax),
            forcelimited=True,
            forcerange=(-tmax, tmax),
        )
    _add_gripper(root)
    # Gravity compensation: the velocity servos then track without a steady-state sag.
    for body in root.find_all("body"):
        body.gravcomp = 1.0
    return root


def _add_gripper(root: mjcf.RootElement) -> None:
    wrist_site = root.find("site", "wristsite")
    b6 = wrist_site.parent
    hand = b6.add("body", name="hand", pos=[0, 0, 0], quat=wrist_site.quat)
    hand.add(
        "geom",
        name="palm",
        type="box",
        size=PALM_HALF,
        pos=[0, 0, PALM_HALF[2] + 0.005],
        rgba=[0.25, 0.25, 0.28, 1],
        mass=0.3,
        contype=3,
        conaffinity=2,
    )
    hand.add(
        "geom",
        name="mount",
        type="cylinder",
        size=[0.034, 0.004],
        pos=[0, 0, 0.002],
        rgba=[0.7, 0.7, 0.7, 1],
        mass=0.02,
        contype=0,
        conaffinity=0,
    )
    hand.add("site", name="tcp", pos=[0, 0, TCP_Z], size=[0.004], rgba=[1, 0, 0, 0.6], group=4)
    finger_len = TCP_Z + PAD_HALF[2] + 0.003 - FINGER_BASE_Z  # finger reaches just past the pads
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = hand.add("body", name=f"finger_{side}_body", pos=[0, 0, FINGER_BASE_Z])
        finger.add(
            "joint",
            name=f"finger_{side}",
            type="slide",
            axis=[0, sign, 0],
            range=FINGER_RANGE,
            limited=True,
            damping=FINGER_DAMPING,
            armature=0.01,
        )
        finger.add(
            "geom",
            name=f"finger_{side}_link",
            type="box",
            size=[0.011, 0.005, finger_len / 2],
            pos=[0, sign * (2 * PAD_HALF[1] + 0.005), finger_len / 2],
            rgba=[0.75, 0.75, 0.78, 1],
            mass=0.05,
            contype=3,
            conaffinity=2,
        )
        finger.add(
            "geom",
            name=f"pad_{side}",
            type="box",
            size=PAD_HALF,
            pos=[0, sign * PAD_HALF[1], TCP_Z - FINGER_BASE_Z],
            rgba=[0.15, 0.55, 0.85, 1],
            mass=0.01,
            friction=[PAD_FRICTION, 0.05, 0.001],
            condim=4,
            contype=3,
            conaffinity=3,
            solref=[0.01, 1],
            solimp=[0.95, 0.99, 0.001],
        )
        root.actuator.add(
            "position",
            name=f"finger_{side}",
            joint=f"finger_{side}",
            kp=FINGER_KP,
            ctrllimited=True,
            ctrlrange=FINGER_RANGE,
            forcelimited=True,
            forcerange=(-FINGER_FORCE, FINGER_FORCE),
        )
    root.contact.add("exclude", body1="finger_left_body", body2="finger_right_body")
    root.contact.add("exclude", body1="hand", body2="finger_left_body")
    root.contact.add("exclude", body1="hand", body2="finger_right_body")
    # Wrist camera: on the palm's side, looking along the approach axis past the fingers.
    hand.add(
        "camera",
        name="wrist",
        pos=[0.06, 0, 0.02],
        xyaxes=[0, 1, 0, 0.936, 0, 0.351],
        fovy=70,
    )
