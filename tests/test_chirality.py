"""The built-in hand is anatomically a right hand (DESIGN.md): (thumb side) x (finger direction)
points out of the palm and flexion closes the fingers toward the palm; so is a hand loaded
from a file in MANO's layout whose geometry is a right hand in MANO's own orientation."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from direg3d.handmodel import ARCHETYPES, HandModel, Keypoint, PoseSampler
from direg3d.handmodel.builtin import RETIRED_TEMPLATES, TEMPLATE_ID
from direg3d.handmodel.kinematics import angles_to_pose
from direg3d.handmodel.skeleton import Joint

TIPS = [Keypoint.INDEX_TIP, Keypoint.MIDDLE_TIP, Keypoint.RING_TIP, Keypoint.LITTLE_TIP]
ZERO3 = np.zeros(3)


@pytest.fixture(scope="module")
def model() -> HandModel:
    return HandModel.default()


def _posed(model: HandModel, angles_deg: np.ndarray) -> np.ndarray:
    pose = angles_to_pose(np.radians(angles_deg), model.frames)
    return model.forward(ZERO3, pose, np.zeros(model.num_shape), ZERO3)[1]


def _rest(model: HandModel) -> np.ndarray:
    return model.forward(ZERO3, np.zeros(45), np.zeros(model.num_shape), ZERO3)[1]


def _anatomy(model: HandModel) -> None:
    rest = _rest(model)
    f = rest[Keypoint.MIDDLE_MCP] - rest[Keypoint.WRIST]
    f /= np.linalg.norm(f)
    radial = rest[Keypoint.INDEX_MCP] - rest[Keypoint.LITTLE_MCP]  # toward the thumb
    normal = model.palm_normal
    # (thumb side) x (finger direction) points out of the palm
    assert np.cross(radial, f) @ normal > 0.9 * np.linalg.norm(radial)
    # the thumb is on the radial side: nearer the index than the little finger
    thumb = rest[Keypoint.THUMB_MCP]
    assert np.linalg.norm(thumb - rest[Keypoint.INDEX_MCP]) < np.linalg.norm(
        thumb - rest[Keypoint.LITTLE_MCP]
    )
    assert (thumb - rest[Keypoint.WRIST]) @ radial > 0
    # a fist closes toward the palm: every fingertip moves to the palmar side
    fist = _posed(model, ARCHETYPES["fist"])
    moved = (fist[TIPS] - rest[TIPS]) @ normal
    assert (moved > 0.005).all(), moved
    # ... and one finger's flexion alone too, at each of its three joints
    for joint in (Joint.INDEX1, Joint.INDEX2, Joint.INDEX3):
        a = np.zeros((15, 3))
        a[joint - 1, 0] = 40.0
        assert (_posed(model, a)[Keypoint.INDEX_TIP] - rest[Keypoint.INDEX_TIP]) @ normal > 0.005
    # positive abduction moves a finger toward the little finger's side
    a = np.zeros((15, 3))
    a[Joint.INDEX1 - 1, 1] = 15.0
    little_side = np.cross(normal, f)
    assert (_posed(model, a)[Keypoint.INDEX_TIP] - rest[Keypoint.INDEX_TIP]) @ little_side > 0.01
    # a pinch brings thumb and index tips together, on the palmar side
    pinch = _posed(model, ARCHETYPES["pinch"])
    assert np.linalg.norm(pinch[Keypoint.THUMB_TIP] - pinch[Keypoint.INDEX_TIP]) < 0.015
    assert (pinch[Keypoint.THUMB_TIP] - rest[Keypoint.THUMB_TIP]) @ normal > 0.01
    # natural sampled poses keep their fingertips on the palmar side of the rest pose, on average
    sampler = PoseSampler(model, 3)
    poses = sampler.sample_poses(400)
    _, kp = model.forward(ZERO3, poses, np.zeros(model.num_shape), ZERO3)
    assert np.mean((kp[:, TIPS] - rest[TIPS]) @ normal) > 0.01


def test_builtin_hand_is_a_right_hand(model):
    assert model.template_id == TEMPLATE_ID
    assert TEMPLATE_ID not in RETIRED_TEMPLATES
    _anatomy(model)
    for frame in model.frames[1:]:
        assert np.linalg.det(frame) == pytest.approx(1.0)


def _mano_layout_file(model: HandModel, path) -> None:
    """The built-in right hand turned into MANO's rest orientation (fingers along -x, palm
    facing -y, thumb toward +z: MANO_RIGHT.pkl's template) and written with MANO's keys."""
    to_mano = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])
    assert np.linalg.det(to_mano) == pytest.approx(1.0)  # a rotation, not a mirror
    v = model.v_template @ to_mano.T
    shapedirs = np.einsum("ij,vjb->vib", to_mano, model.shapedirs)
    data = {
        "v_template": v,
        "shapedirs": shapedirs,
        "posedirs": np.zeros((v.shape[0], 3, 135)),
        "J_regressor": model.j_regressor,
        "weights": model.weights,
        "kintree_table": np.array(
            [[4294967295, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], list(range(16))]
        ),
        "f": model.faces.astype(np.uint32),
        "hands_components": np.eye(45),
        "hands_mean": np.zeros(45),
    }
    path.write_bytes(pickle.dumps(data, protocol=2))


def test_mano_layout_right_hand(model, tmp_path, monkeypatch):
    from direg3d.handmodel import mano

    # the file's fingertips are the built-in hand's, not MANO's vertex numbers
    monkeypatch.setattr(mano, "MANO_TIP_VERTICES", model.tip_vertices)
    path = tmp_path / "MANO_RIGHT.pkl"
    _mano_layout_file(model, path)
    loaded = HandModel.from_mano(path)
    # MANO's right hand: palm toward -y, fingers along -x
    np.testing.assert_allclose(loaded.palm_normal, [0.0, -1.0, 0.0], atol=0.05)
    assert loaded.rest_axes[0, 0] < -0.99
    _anatomy(loaded)
    # MANO's convention for a right hand: flexing the index MCP is a rotation about about +z
    a = np.zeros((15, 3))
    a[Joint.INDEX1 - 1, 0] = 30.0
    axis = angles_to_pose(np.radians(a), loaded.frames)[0:3]
    assert axis[2] / np.linalg.norm(axis) > 0.95
    with pytest.raises(ValueError, match="right hand"):
        HandModel.from_mano(path, side="left")
