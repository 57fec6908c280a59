"""Rotations, anatomical joint frames and MANO-style linear blend skinning in NumPy.

The maths follows MANO (Romero et al., SIGGRAPH Asia 2017, eqs. 1-3, as in SMPL):

    v_shaped = T + S beta                         shape blend shapes
    J        = R_J v_shaped                       joint regressor
    v_posed  = v_shaped + P (R(theta) - I)        pose-corrective blend shapes (optional)
    G_j      = G_parent(j) [R_j | J_j - J_parent(j)]
    v        = sum_j w_ij (G_j [I | -J_j]) v_posed  linear blend skinning

All functions accept leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

from direg3d.geometry.transforms import axis_angle_to_matrix
from direg3d.handmodel.skeleton import NUM_JOINTS, Joint


def rodrigues(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3) radians -> rotation matrices (..., 3, 3) (the geometry package's)."""
    return axis_angle_to_matrix(rotvec)


def matrix_to_rotvec(matrix: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> axis-angle (..., 3), angles in [0, pi]."""
    m = np.asarray(matrix, dtype=np.float64)
    cos = np.clip((np.trace(m, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
    )
    sin = np.sin(angle)
    small = sin < 1e-6
    scale = np.where(small, 0.5, angle / (2.0 * np.where(small, 1.0, sin)))
    out = w * scale[..., None]
    # near pi the skew part vanishes: recover the axis from the symmetric part
    near_pi = cos < -0.999
    if np.any(near_pi):
        sym = (m[near_pi] + np.eye(3)) / 2.0
        axis = np.sqrt(np.clip(np.diagonal(sym, axis1=-2, axis2=-1), 0, None))
        sign = np.sign(np.where(np.abs(w[near_pi]) > 1e-12, w[near_pi], 1.0))
        axis = axis * sign
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        out[near_pi] = axis * angle[near_pi][..., None]
    return out


def _rx(a):
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(*np.shape(a), 3, 3)


def _ry(a):
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(*np.shape(a), 3, 3)


def _rz(a):
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(*np.shape(a), 3, 3)


def anatomical_to_matrix(angles: np.ndarray) -> np.ndarray:
    """(flexion, abduction, twist) (..., 3) radians -> rotation (..., 3, 3) in the joint frame.

    Joint frame axes: x along the distal bone (twist), y the flexion axis, z the abduction axis.
    R = Ry(flexion) Rz(abduction) Rx(twist): abduction, the smallest range, is the middle angle,
    so flexion up to 110 degrees stays far from gimbal lock.
    """
    a = np.asarray(angles, dtype=np.float64)
    return _ry(a[..., 0]) @ _rz(a[..., 1]) @ _rx(a[..., 2])


def matrix_to_anatomical(matrix: np.ndarray) -> np.ndarray:
    """Inverse of :func:`anatomical_to_matrix` for |abduction| < 90 degrees; (..., 3)."""
    m = np.asarray(matrix, dtype=np.float64)
    abduction = np.arcsin(np.clip(m[..., 1, 0], -1.0, 1.0))
    twist = np.arctan2(-m[..., 1, 2], m[..., 1, 1])
    flexion = np.arctan2(-m[..., 2, 0], m[..., 0, 0])
    return np.stack([flexion, abduction, twist], axis=-1)


def joint_frames(
    joints: np.ndarray, children: np.ndarray, palm_normal: np.ndarray, thumb_pronation: float
) -> np.ndarray:
    """Anatomical frames (16, 3, 3) of a right hand's rest pose: rotations (det +1) whose
    columns are the twist, flexion and abduction axes, so that :func:`anatomical_to_matrix`'s
    positive angles close a finger toward the palm (flexion), move it toward the little finger
    (abduction) and turn it right-handedly about its proximal direction (twist).

    For a finger with unit distal direction d and palm normal n (made orthogonal to d), a
    positive rotation about d x n (the thumb's side, for a right hand) turns d toward n, and one
    about n turns d toward n x d (the little finger's side): the frame is [-d, d x n, n]. The
    thumb's "palm" is m, the palm normal turned about the thumb's bone by ``thumb_pronation``
    toward the little finger's side (n x d): the thumb flexes across the palm, toward m, and
    abducts palmarly, so its frame is [d, d x m, -m]. (Version 1 of the built-in hand used
    [d, d x n, n], a reflection: every angle turned the other way and the "right" hand moved
    like a left one.)

    Parameters
    ----------
    joints : np.ndarray, (16, 3)
        Rest-pose joint positions (MANO order), metres.
    children : np.ndarray, (16, 3)
        The point each joint's distal bone points to (next joint or fingertip).
    palm_normal : np.ndarray, (3,)
        Unit normal out of the palm (palmar side), (thumb side) x (finger direction).
    thumb_pronation : float
        Turn of the thumb's flexion direction from the palm normal, radians: the thumb's nail
        faces sideways, so its flexion moves it across the palm rather than into it.
    """
    frames = np.tile(np.eye(3), (NUM_JOINTS, 1, 1))
    for j in range(1, NUM_JOINTS):
        d = children[j] - joints[j]
        d /= np.linalg.norm(d)
        n = palm_normal - d * np.dot(palm_normal, d)
        n /= np.linalg.norm(n)
        if j >= 13:  # thumb
            c, s = np.cos(thumb_pronation), np.sin(thumb_pronation)
            m = c * n + s * np.cross(n, d)
            frames[j] = np.stack([d, np.cross(d, m), -m], axis=1)
        else:
            frames[j] = np.stack([-d, np.cross(d, n), n], axis=1)
    return frames


def palm_frame(joints: np.ndarray) -> np.ndarray:
    """The rest pose's hand axes (3, 3) of a right hand from its joints (16, 3), MANO order.

    Columns: finger direction f (wrist -> middle MCP), little-finger side (n x f) and palm
    normal n = (thumb side) x f, the thumb side being little MCP -> index MCP made orthogonal
    to f. A right hand's palm normal points out of the palm (DESIGN.md).
    """
    f = joints[Joint.MIDDLE1] - joints[Joint.WRIST]
    f = f / np.linalg.norm(f)
    t = joints[Joint.INDEX1] - joints[Joint.LITTLE1]
    t = t - f * np.dot(t, f)
    t /= np.linalg.norm(t)
    n = np.cross(t, f)
    return np.stack([f, np.cross(n, f), n], axis=1)


def angles_to_pose(angles: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Anatomical angles (..., 15, 3) -> MANO pose (..., 45) axis-angle in the rest frame."""
    local = anatomical_to_matrix(angles)
    b = frames[1:]
    rot = b @ local @ np.swapaxes(b, -1, -2)
    return matrix_to_rotvec(rot).reshape(*np.shape(angles)[:-2], 45)


def pose_to_angles(pose: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """MANO pose (..., 45) -> anatomical angles (..., 15, 3)."""
    pose = np.asarray(pose, dtype=np.float64)
    rot = rodrigues(pose.reshape(*pose.shape[:-1], 15, 3))
    b = frames[1:]
    return matrix_to_anatomical(np.swapaxes(b, -1, -2) @ rot @ b)


def lbs(
    shape: np.ndarray,
    full_pose: np.ndarray,
    v_template: np.ndarray,
    shapedirs: np.ndarray,
    posedirs: np.ndarray | None,
    j_regressor: np.ndarray,
    parents: np.ndarray,
    weights: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """MANO linear blend skinning.

    Parameters
    ----------
    shape : (..., B) shape coefficients
    full_pose : (..., 16, 3) axis-angle per joint, joint 0 the global orientation
    v_template : (V, 3); shapedirs : (V, 3, B); posedirs : (V, 3, 135) or None
    j_regressor : (16, V); parents : (16,); weights : (V, 16)

    Returns
    -------
    vertices : (..., V, 3) and joints : (..., 16, 3), metres, before translation.
    """
    v_shaped = v_template + np.einsum("vcb,...b->...vc", shapedirs, shape)
    joints = np.einsum("jv,...vc->...jc", j_regressor, v_shaped)
    rot = rodrigues(full_pose)  # (..., 16, 3, 3)
    v_posed = v_shaped
    if posedirs is not None:
        feat = (rot[..., 1:, :, :] - np.eye(3)).reshape(*rot.shape[:-3], -1)
        v_posed = v_shaped + np.einsum("vcp,...p->...vc", posedirs, feat)
    rel = joints.copy()
    rel[..., 1:, :] = joints[..., 1:, :] - joints[..., parents[1:], :]
    batch = rot.shape[:-3]
    g = np.zeros((*batch, NUM_JOINTS, 4, 4))
    g[..., 3, 3] = 1.0
    g[..., 0, :3, :3] = rot[..., 0, :, :]
    g[..., 0, :3, 3] = rel[..., 0, :]
    for j in range(1, NUM_JOINTS):
        local = np.zeros((*batch, 4, 4))
        local[..., :3, :3] = rot[..., j, :, :]
        local[..., :3, 3] = rel[..., j, :]
        local[..., 3, 3] = 1.0
        g[..., j, :, :] = g[..., parents[j], :, :] @ local
    posed_joints = g[..., :3, 3].copy()
    # remove the rest-pose joint location: A_j = G_j [I | -J_j]
    a = g.copy()
    a[..., :3, 3] -= np.einsum("...jab,...jb->...ja", g[..., :3, :3], joints)
    t = np.einsum("vj,...jab->...vab", weights, a)
    verts = np.einsum("...vab,...vb->...va", t[..., :3, :3], v_posed) + t[..., :3, 3]
    return verts, posed_joints
