"""Hand model: skeleton, the built-in hand, the MANO loader, skinning and pose sampling.

``import direg3d.handmodel`` needs only NumPy; ``HandLayer`` (torch) is imported on first use,
so the data generator and the runtime never load torch.
"""

from direg3d.handmodel.model import HandModel
from direg3d.handmodel.sampler import ARCHETYPES, PoseSampler, PoseSamplerOptions
from direg3d.handmodel.skeleton import (
    BONES,
    JOINT_LIMITS,
    JOINT_PARENTS,
    KEYPOINT_PARENTS,
    Bone,
    Joint,
    JointLimits,
    Keypoint,
)

__all__ = [
    "ARCHETYPES",
    "BONES",
    "JOINT_LIMITS",
    "JOINT_PARENTS",
    "KEYPOINT_PARENTS",
    "Bone",
    "HandLayer",
    "HandModel",
    "Joint",
    "JointLimits",
    "Keypoint",
    "PoseSampler",
    "PoseSamplerOptions",
]


def __getattr__(name: str):
    if name == "HandLayer":
        from direg3d.handmodel.layer import HandLayer

        return HandLayer
    raise AttributeError(f"module 'direg3d.handmodel' has no attribute {name!r}")
