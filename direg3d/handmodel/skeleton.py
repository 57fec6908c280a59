"""The hand's skeleton: 21 keypoints, 16 articulated joints (MANO's order), bones and limits.

Keypoints follow DESIGN.md (MANO/OpenPose order). Articulated joints follow MANO's kinematic
tree so that a 45-D pose vector means the same thing for the built-in hand and for an official
MANO file: joint 0 is the wrist (root, ``global_orient``), then index, middle, little, ring and
thumb, three joints each (pose[3 (j - 1) : 3 j] is joint j's axis-angle).

Joint limits are anatomical angles in each joint's own frame (see ``JointLimits``), from the
active ranges of motion in:

- Hume M.C. et al., "Functional range of motion of the joints of the hand", J. Hand Surg. 15A
  (1990): MCP flexion to 90 deg (61 functional), PIP to 100-110, DIP to 80-90; thumb MCP to 56,
  IP to 80.
- Cobos S. et al., "Efficient human hand kinematics for manipulation tasks", IROS 2008: MCP
  abduction about +/-15-20 deg (index widest), MCP hyperextension to about -30 deg, thumb CMC
  flexion/abduction ranges.
- Lee J. and Kunii T.L., "Model-based analysis of hand posture", IEEE CG&A 15(5) (1995): DIP
  coupled to PIP, small passive twist at the MCP joints.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Keypoint(IntEnum):
    """The 21 keypoints, DESIGN.md order."""

    WRIST = 0
    THUMB_CMC = 1
    THUMB_MCP = 2
    THUMB_IP = 3
    THUMB_TIP = 4
    INDEX_MCP = 5
    INDEX_PIP = 6
    INDEX_DIP = 7
    INDEX_TIP = 8
    MIDDLE_MCP = 9
    MIDDLE_PIP = 10
    MIDDLE_DIP = 11
    MIDDLE_TIP = 12
    RING_MCP = 13
    RING_PIP = 14
    RING_DIP = 15
    RING_TIP = 16
    LITTLE_MCP = 17
    LITTLE_PIP = 18
    LITTLE_DIP = 19
    LITTLE_TIP = 20


class Joint(IntEnum):
    """The 16 articulated joints in MANO's order (the pose vector's order)."""

    WRIST = 0
    INDEX1 = 1
    INDEX2 = 2
    INDEX3 = 3
    MIDDLE1 = 4
    MIDDLE2 = 5
    MIDDLE3 = 6
    LITTLE1 = 7
    LITTLE2 = 8
    LITTLE3 = 9
    RING1 = 10
    RING2 = 11
    RING3 = 12
    THUMB1 = 13
    THUMB2 = 14
    THUMB3 = 15


NUM_KEYPOINTS = 21
NUM_JOINTS = 16
#: Parent of each articulated joint (-1 for the root), MANO's kintree.
JOINT_PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14])

#: Fingers in keypoint order, with their three articulated joints (proximal to distal).
FINGERS = {
    "thumb": (Joint.THUMB1, Joint.THUMB2, Joint.THUMB3),
    "index": (Joint.INDEX1, Joint.INDEX2, Joint.INDEX3),
    "middle": (Joint.MIDDLE1, Joint.MIDDLE2, Joint.MIDDLE3),
    "ring": (Joint.RING1, Joint.RING2, Joint.RING3),
    "little": (Joint.LITTLE1, Joint.LITTLE2, Joint.LITTLE3),
}

#: Keypoint k comes from joint JOINT_OF_KEYPOINT[k], or from fingertip vertex (value >= 16:
#: index 16 + finger number in FINGERS order). The joint regressor's 16 rows plus the five
#: fingertip vertices are stacked as [joints (16), tips (thumb, index, middle, ring, little)].
KEYPOINT_SOURCE = np.array(
    [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]
)


@dataclass(frozen=True)
class Bone:
    """A bone between two keypoints (parent -> child)."""

    parent: Keypoint
    child: Keypoint
    finger: str


def _bones() -> tuple[Bone, ...]:
    out = []
    for finger in FINGERS:
        kps = [Keypoint[f"{finger.upper()}_{n}"] for n in _KP_NAMES[finger]]
        chain = [Keypoint.WRIST, *kps]
        out.extend(Bone(a, b, finger) for a, b in zip(chain[:-1], chain[1:], strict=True))
    return tuple(out)


_KP_NAMES = {
    "thumb": ("CMC", "MCP", "IP", "TIP"),
    "index": ("MCP", "PIP", "DIP", "TIP"),
    "middle": ("MCP", "PIP", "DIP", "TIP"),
    "ring": ("MCP", "PIP", "DIP", "TIP"),
    "little": ("MCP", "PIP", "DIP", "TIP"),
}

#: The 20 bones as one table: wrist -> CMC/MCP -> ... -> tip for each finger.
BONES: tuple[Bone, ...] = _bones()
#: Parent keypoint of each keypoint (-1 for the wrist), from BONES.
KEYPOINT_PARENTS = np.full(NUM_KEYPOINTS, -1)
for _bone in BONES:
    KEYPOINT_PARENTS[_bone.child] = _bone.parent
BONE_INDEX = np.array([[b.parent, b.child] for b in BONES])


def hand_size(keypoints: np.ndarray) -> np.ndarray:
    """Sum of the 20 bone lengths of keypoints (..., 21, 3): the skeleton's scale, in their unit."""
    b = keypoints[..., BONE_INDEX[:, 1], :] - keypoints[..., BONE_INDEX[:, 0], :]
    return np.linalg.norm(b, axis=-1).sum(-1)


@dataclass(frozen=True)
class JointLimits:
    """Active range of one joint, degrees, in the joint's anatomical frame.

    flexion: rotation that curls the distal segment toward the palm (negative = hyperextension);
    abduction: rotation in the palm plane (positive toward the little finger's side);
    twist: rotation about the distal bone's own axis.
    """

    flexion: tuple[float, float]
    abduction: tuple[float, float]
    twist: tuple[float, float]

    def as_array(self) -> np.ndarray:
        """(3, 2) [[lo, hi] for flexion, abduction, twist], radians."""
        return np.radians(np.array([self.flexion, self.abduction, self.twist]))


_MCP = JointLimits((-30.0, 90.0), (-15.0, 15.0), (-8.0, 8.0))
_PIP = JointLimits((-5.0, 105.0), (-3.0, 3.0), (-3.0, 3.0))
_DIP = JointLimits((-10.0, 80.0), (-3.0, 3.0), (-3.0, 3.0))

#: Limits per articulated joint (index by Joint); the wrist's global rotation is unlimited.
JOINT_LIMITS: dict[Joint, JointLimits] = {
    Joint.INDEX1: JointLimits((-30.0, 90.0), (-20.0, 15.0), (-8.0, 8.0)),
    Joint.INDEX2: _PIP,
    Joint.INDEX3: _DIP,
    Joint.MIDDLE1: _MCP,
    Joint.MIDDLE2: _PIP,
    Joint.MIDDLE3: _DIP,
    Joint.RING1: JointLimits((-30.0, 90.0), (-15.0, 18.0), (-8.0, 8.0)),
    Joint.RING2: _PIP,
    Joint.RING3: _DIP,
    Joint.LITTLE1: JointLimits((-35.0, 90.0), (-15.0, 25.0), (-10.0, 10.0)),
    Joint.LITTLE2: _PIP,
    Joint.LITTLE3: JointLimits((-10.0, 85.0), (-3.0, 3.0), (-3.0, 3.0)),
    # thumb CMC: flexion across the palm, abduction away from the palm, opposition twist
    Joint.THUMB1: JointLimits((-20.0, 50.0), (-15.0, 45.0), (-20.0, 35.0)),
    Joint.THUMB2: JointLimits((-10.0, 60.0), (-8.0, 8.0), (-5.0, 5.0)),
    Joint.THUMB3: JointLimits((-15.0, 85.0), (-3.0, 3.0), (-3.0, 3.0)),
}


def limits_array() -> np.ndarray:
    """Limits of joints 1..15 as an array (15, 3, 2) radians (flexion, abduction, twist)."""
    return np.stack([JOINT_LIMITS[Joint(j)].as_array() for j in range(1, NUM_JOINTS)])
