"""The shipped hand detector on hard input (issue 25): black and noise frames, frames without a
hand, a hand at the image's edge, two overlapping hands: no crash, no invented hands, at most
one box per camera and side, and a tracker that goes on."""

import numpy as np
import pytest

from direg3d.assets import shipped_detector
from direg3d.geometry import default_rig
from direg3d.runtime.detector import HandDetector

pytestmark = pytest.mark.skipif(not shipped_detector().is_file(), reason="no shipped detector")


@pytest.fixture(scope="module", params=["alone", "with_verifier"])
def detector(request):
    """The shipped detector alone (each camera alone), and as the tracker runs it (cross-view
    confirmation and the shipped verifier)."""
    from direg3d.assets import shipped_verifier
    from direg3d.detector.stereo import StereoOptions
    from direg3d.detector.verify import HandVerifier

    if request.param == "alone":
        return HandDetector(shipped_detector(), default_rig())
    if shipped_verifier() is None:
        pytest.skip("no shipped verifier")
    verifier = HandVerifier(shipped_verifier())
    return HandDetector(
        shipped_detector(), default_rig(), stereo=StereoOptions(), verifier=verifier
    )


def _frames(seed: int, count: int = 12, **scene):
    from direg3d.handmodel import HandModel
    from direg3d.synth.dataset import SynthConfig, make_frame
    from direg3d.synth.scene import SceneOptions

    rig = default_rig()
    config = SynthConfig(rigs=(rig,), scene=SceneOptions(**scene))
    rng = np.random.default_rng(seed)
    return [make_frame(rng, HandModel.default(), config) for _ in range(count)]


def test_black_and_noise_frames_give_no_hands(detector):
    rng = np.random.default_rng(0)
    for frame in (
        np.zeros((480, 640), np.uint8),
        np.full((480, 640), 255, np.uint8),
        rng.integers(0, 256, (480, 640), dtype=np.uint8),
        (rng.normal(40, 12, (480, 640)).clip(0, 255)).astype(np.uint8),
    ):
        found, _ = detector.detect([frame, frame])
        assert found == []


def test_frames_without_hands_give_no_hands(detector):
    false = 0
    for fr in _frames(11, hand_count_p=(1.0, 0.0, 0.0)):
        found, _ = detector.detect([v.image for v in fr.views])
        false += len(found)
    assert false == 0


def test_hands_at_the_edge_and_overlapping_hands_give_one_box_per_camera_and_side(detector):
    from direg3d.detector.decode import box_iou
    from direg3d.detector.targets import labels_from_views

    hits = total = 0
    for seed, scene in ((12, {"periphery_share": 1.0}), (13, {"overlap_p": 1.0})):
        # 40 frames each: on 12 the share swung from 0.82 to 0.94 between seeds
        for fr in _frames(seed, 40, hand_count_p=(0.0, 0.0, 1.0), **scene):
            found, maps = detector.detect([v.image for v in fr.views])
            assert np.isfinite(maps).all()
            keys = [(d.camera, d.side) for d in found]
            assert len(keys) == len(set(keys))  # one box per camera and side
            labels = labels_from_views(
                fr.views, [h.side for h in fr.scene.hands], [rc.camera for rc in fr.scene.rig]
            )
            for d in found:
                k = fr.scene.rig.index(d.camera)
                truth = labels.boxes_raw[k][labels.side[k] >= 0]
                total += 1
                hits += bool(len(truth)) and box_iou(np.array(d.box), truth).max() >= 0.3
    # what it reports is a hand (of either side): no boxes on forearms, props or background
    assert total > 0 and hits / total >= 0.9
