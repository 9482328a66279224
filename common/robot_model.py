"""The one place that knows the youBot description, shared by both farside sites.

The MJCF in ``common/robot/youbot.xml`` is the single source of geometry: MuJoCo simulates
it on the remote site and Pinocchio reads the same file here for kinematics, so the two
can never drift apart. Joint values come in two conventions:

* youBot convention: what the real youBot driver reports (always positive-ish values,
  candle pose = ``CANDLE_YOUBOT_RAD``, limits = paper Table 3);
* model convention: what the MJCF / MuJoCo / Pinocchio use, ``model = youbot - CANDLE``,
  so model zero is the candle pose (arm straight up, arm plane facing the base's +x).

Axis signs are the youBot's own, so only the offset differs: joint 1 and joint 5 turn
about -z (positive = clockwise seen from above / from the tool tip looking back), joints
2..4 about +y (positive tilts the arm forward, towards +x of the arm plane).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

ROBOT_MJCF: Path = (Path(__file__).resolve().parent / "robot" / "youbot.xml").resolve()

ARM_JOINTS: tuple[str, ...] = tuple(f"arm_joint_{i}" for i in range(1, 6))
GRIPPER_JOINTS: tuple[str, ...] = ("gripper_finger_left", "gripper_finger_right")
BASE_JOINTS: tuple[str, ...] = ("base_x", "base_y", "base_yaw")

# youBot "candle" pose (arm straight up) in the youBot's joint convention; model zero.
CANDLE_YOUBOT_RAD: np.ndarray = np.array([2.9496, 1.13446, -2.54818, 1.78896, 2.9234])
CANDLE_YOUBOT_RAD.setflags(write=False)

# Paper Table 3 limits, youBot convention, rows = joints 1..5, columns = (lower, upper).
YOUBOT_LIMITS_RAD: np.ndarray = np.array(
    [
        [0.0100692, 5.84014],
        [0.0100692, 2.61799],
        [-5.02655, -0.015708],
        [0.0221239, 3.4292],
        [0.110619, 5.64159],
    ]
)
YOUBOT_LIMITS_RAD.setflags(write=False)

# Same limits in the model convention; the MJCF joint ranges are exactly these.
ARM_LIMITS_RAD: np.ndarray = YOUBOT_LIMITS_RAD - CANDLE_YOUBOT_RAD[:, None]
ARM_LIMITS_RAD.setflags(write=False)

# Conservative joint speed limits (the youBot driver allows ~1.57 rad/s).
ARM_VELOCITY_LIMIT_RAD_S: np.ndarray = np.array([1.0, 1.0, 1.2, 1.5, 1.5])
ARM_VELOCITY_LIMIT_RAD_S.setflags(write=False)

# Per-finger slide position; the inner gap between the pads is left + right.
# Open travel is 0.024 m per finger (real youBot: 0.0115) so a 4 cm object fits.
GRIPPER_OPEN_M: float = 0.024
GRIPPER_CLOSED_M: float = 0.0

# Fixed mounting geometry (matches the MJCF; handy for sanity checks and IK seeds).
ARM_MOUNT_IN_BASE_M: np.ndarray = np.array([0.143, 0.0, 0.100])
ARM_MOUNT_IN_BASE_M.setflags(write=False)
DH_D1_M, DH_A1_M, DH_A2_M, DH_A3_M, DH_D5_M = 0.147, 0.033, 0.155, 0.135, 0.2175


def youbot_to_model(q_youbot: np.ndarray) -> np.ndarray:
    """Convert arm angles from the youBot driver convention to the model (candle = 0)."""
    return np.asarray(q_youbot, dtype=float) - CANDLE_YOUBOT_RAD


def model_to_youbot(q_model: np.ndarray) -> np.ndarray:
    """Convert arm angles from the model convention back to what the youBot expects."""
    return np.asarray(q_model, dtype=float) + CANDLE_YOUBOT_RAD


class ArmKinematics:
    """Forward kinematics of the arm in the base frame, via Pinocchio on ``ROBOT_MJCF``.

    The Pinocchio model also contains the planar base (one composite joint, held at 0)
    and the two finger slides (held at 0); callers only pass the 5 arm angles.
    """

    def __init__(self, mjcf_path: Path = ROBOT_MJCF) -> None:
        self.model: pin.Model = pin.buildModelFromMJCF(str(mjcf_path))
        self.data: pin.Data = self.model.createData()
        self.arm_idx_q: np.ndarray = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in ARM_JOINTS])
        self._base_frame_id = self.model.getFrameId("base_link")
        self._q = pin.neutral(self.model)

    def full_q(self, q_arm: np.ndarray) -> np.ndarray:
        """Full Pinocchio configuration: base and fingers at 0, arm at ``q_arm``."""
        q_arm = np.asarray(q_arm, dtype=float).reshape(-1)
        if q_arm.shape != (len(ARM_JOINTS),):
            raise ValueError(f"q_arm must have {len(ARM_JOINTS)} entries, got {q_arm.shape}")
        q = self._q.copy()
        q[self.arm_idx_q] = q_arm
        return q

    def frame_in_base(self, q_arm: np.ndarray, frame: str = "ee") -> np.ndarray:
        """4x4 ``base_from_frame`` of any MJCF body/site/joint frame (e.g. "ee", "marker")."""
        if not self.model.existFrame(frame):
            raise KeyError(f"no frame {frame!r} in {self.model.name}")
        pin.framesForwardKinematics(self.model, self.data, self.full_q(q_arm))
        world_from_base = self.data.oMf[self._base_frame_id]
        world_from_frame = self.data.oMf[self.model.getFrameId(frame)]
        return (world_from_base.actInv(world_from_frame)).homogeneous.copy()

    def marker_in_base(self, q_arm: np.ndarray) -> np.ndarray:
        """(3,) centre of the blue wrist marker sphere in the base frame, metres."""
        return self.frame_in_base(q_arm, "marker")[:3, 3].copy()
