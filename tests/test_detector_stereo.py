"""Cross-view confirmation of the detector's candidates (``detector/stereo.py``): boxes of one
hand projected into the default rig's two cameras are one hand, boxes off the epipolar curve or
of another metric size are not, and a pair shares its score and side evidence; decoding each
camera alone is the plain decoder's output mapped to raw pixels."""

import numpy as np
import pytest

from direg3d.detector.decode import Candidates, decode
from direg3d.detector.frames import canvas_affine, invert_affine, transform_boxes
from direg3d.detector.stereo import (
    StereoOptions,
    decode_views,
    fuse_views,
    pair_costs,
    proposals,
)
from direg3d.geometry import default_rig
from direg3d.geometry.boxes import square_boxes


def _box_of(rc, point_rig, size_m):
    """The square box (raw pixels) of a hand of metric size ``size_m`` centred at a rig point."""
    cam = rc.camera
    p = rc.rig_to_camera(np.asarray(point_rig)[None])[0]
    px, ok = cam.project(p[None])
    assert ok[0]
    # the box's side: the pixel distance of two points size_m apart across the ray
    across = np.cross(p, [0.0, 1.0, 0.0])
    across *= 0.5 * size_m / np.linalg.norm(across)
    ends, _ = cam.project(np.stack([p - across, p + across]))
    side = np.linalg.norm(ends[1] - ends[0])
    c = px[0]
    return np.array([c[0] - side / 2, c[1] - side / 2, c[0] + side / 2, c[1] + side / 2])


def same_hand(view_a, view_b, options):
    return np.isfinite(pair_costs(view_a, view_b, options)[0])


def _view(rc, boxes, scores, p_left):
    cand = Candidates(np.array(scores, float), np.array(p_left, float), np.array(boxes, float))
    return cand, rc.camera, rc.T_rig_cam


@pytest.mark.parametrize("point", [(-0.15, 0.2, 0.35), (0.1, 0.25, 0.6), (0.02, 0.1, 0.9)])
def test_one_hand_in_two_cameras_is_one_hand(point):
    rig = default_rig()
    a, b = rig[rig.names[0]], rig[rig.names[1]]
    box_a, box_b = _box_of(a, point, 0.18), _box_of(b, point, 0.18)
    opt = StereoOptions()
    assert same_hand(_view(a, [box_a], [0.9], [0.5]), _view(b, [box_b], [0.9], [0.5]), opt)[0, 0]
    # moved by a box side off the hand in one camera: another hand
    off = box_b + np.array([1, 0, 1, 0]) * (box_b[2] - box_b[0])
    assert not same_hand(_view(a, [box_a], [0.9], [0.5]), _view(b, [off], [0.9], [0.5]), opt)[0, 0]
    # the same centre, but a box of 2.5 x the metric size: another thing
    c, half = 0.5 * (box_b[:2] + box_b[2:]), 1.25 * (box_b[2] - box_b[0])
    big = np.concatenate([c - half, c + half])
    assert not same_hand(_view(a, [box_a], [0.9], [0.5]), _view(b, [big], [0.9], [0.5]), opt)[0, 0]


def test_a_candidate_under_the_floor_is_no_ones_partner():
    rig = default_rig()
    a, b = rig[rig.names[0]], rig[rig.names[1]]
    p = (0.0, 0.2, 0.45)
    va = _view(a, [_box_of(a, p, 0.18)], [0.1], [0.5])
    vb = _view(b, [_box_of(b, p, 0.18)], [0.9], [0.5])
    assert not same_hand(va, vb, StereoOptions(floor=0.2))[0, 0]
    assert same_hand(va, vb, StereoOptions(floor=0.05))[0, 0]


def test_a_pair_shares_its_score_and_side_and_a_lone_candidate_loses_some():
    rig = default_rig()
    a, b = rig[rig.names[0]], rig[rig.names[1]]
    hand, other = (-0.1, 0.2, 0.4), (0.2, 0.25, 0.5)
    views = [
        _view(a, [_box_of(a, hand, 0.18), _box_of(a, other, 0.18)], [0.45, 0.6], [0.3, 0.5]),
        _view(b, [_box_of(b, hand, 0.18)], [0.8], [0.95]),
    ]
    opt = StereoOptions(support=0.75)
    fused, pairs = fuse_views(
        [v[0] for v in views], [v[1] for v in views], [v[2] for v in views], opt
    )
    assert pairs == [(0, 0, 1, 0)]
    assert fused[0].score[0] == pytest.approx(1 - 0.55 * (1 - 0.75 * 0.8))
    assert fused[1].score[0] == pytest.approx(1 - 0.2 * (1 - 0.75 * 0.45))
    # the other hand: camera b sees where it is, yet has nothing there: a lone candidate
    assert fused[0].score[1] == pytest.approx(0.6 * opt.lone_factor)
    assert fused[0].p_left[1] == pytest.approx(0.5)
    # the sides: the summed logits, the same for both views
    both = np.log(0.3 / 0.7) + np.log(0.95 / 0.05)
    assert fused[0].p_left[0] == pytest.approx(1 / (1 + np.exp(-both)))
    assert fused[1].p_left[0] == pytest.approx(fused[0].p_left[0])
    # no support, no side fusion: nothing changes
    none, _ = fuse_views(
        [v[0] for v in views],
        [v[1] for v in views],
        [v[2] for v in views],
        StereoOptions(support=0.0, fuse_sides=False, lone_factor=1.0),
    )
    for got, v in zip(none, views, strict=True):
        assert np.allclose(got.score, v[0].score) and np.allclose(got.p_left, v[0].p_left)


def _maps(boxes_canvas, logit=2.0, side=-3.0):
    """Maps (5, 40, 40) with one candidate per box (a peak of ``logit``; offset and size exact)."""
    maps = np.full((5, 40, 40), -8.0, np.float32)
    maps[1] = side
    maps[2:4] = 0.0
    for b in boxes_canvas:
        cx, cy = 0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])
        ix, iy = int((cx + 0.5) // 4), int((cy + 0.5) // 4)
        maps[0, iy, ix] = logit
        maps[2, iy, ix] = (cx + 0.5) / 4 - ix - 0.5
        maps[3, iy, ix] = (cy + 0.5) / 4 - iy - 0.5
        maps[4, iy, ix] = np.log((b[2] - b[0]) / 16.0)
    return maps


def test_decoding_each_camera_alone_is_the_decoder_mapped_to_raw_pixels():
    rig = default_rig()
    aff = [canvas_affine(rc.camera.width, rc.camera.height, 0) for rc in rig]
    maps = np.stack([_maps([[40, 30, 70, 60]]), _maps([[90, 50, 110, 70], [20, 20, 36, 36]])])
    to_raw = np.stack([invert_affine(a) for a in aff])
    cams, ts = [rc.camera for rc in rig], [rc.T_rig_cam for rc in rig]
    scores, boxes = decode_views(maps, to_raw, cams, ts, 0.5, None)
    ref_s, ref_b = decode(maps, 0.5)
    assert np.array_equal(scores > 0, ref_s > 0) and np.allclose(scores, ref_s)
    for k in range(2):
        ok = ref_s[k] > 0
        assert np.allclose(boxes[k, ok], square_boxes(transform_boxes(ref_b[k, ok], to_raw[k])))


def test_a_hand_both_cameras_see_weakly_is_found_and_a_phantom_in_one_is_not():
    rig = default_rig()
    a, b = rig[rig.names[0]], rig[rig.names[1]]
    aff = [canvas_affine(rc.camera.width, rc.camera.height, 0) for rc in rig]
    p = (-0.05, 0.22, 0.45)
    raw = [_box_of(a, p, 0.18), _box_of(b, p, 0.18)]
    canvas = [transform_boxes(r, m) for r, m in zip(raw, aff, strict=True)]
    phantom = [[120.0, 10.0, 140.0, 30.0]]
    # heat logit -0.3: 0.43 alone, under the threshold 0.5 in each camera
    maps = np.stack([_maps([canvas[0]] + phantom, -0.3), _maps([canvas[1]], -0.3)])
    to_raw = np.stack([invert_affine(m) for m in aff])
    cams, ts = [a.camera, b.camera], [a.T_rig_cam, b.T_rig_cam]
    alone, _ = decode_views(maps, to_raw, cams, ts, 0.5, None)
    assert (alone == 0).all()
    scores, boxes = decode_views(maps, to_raw, cams, ts, 0.5, StereoOptions())
    assert (scores[:, 0] > 0.5).all() and (scores[:, 1] == 0).all()  # right hands (side -3)
    for k in range(2):
        c = 0.5 * (boxes[k, 0, :2] + boxes[k, 0, 2:])
        assert np.allclose(c, 0.5 * (raw[k][:2] + raw[k][2:]), atol=1.0)


def test_stereo_options_refuse_bad_values():
    for bad in (
        dict(max_epipolar=0.0),
        dict(max_size_ratio=0.9),
        dict(depth_m=(0.5, 0.2)),
        dict(support=1.5),
        dict(floor=0.0),
        dict(lone_factor=0.0),
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            StereoOptions(**bad)


def test_detector_options_take_stereo_options_or_none():
    from direg3d.runtime.detector import DetectorOptions

    assert isinstance(DetectorOptions().stereo, StereoOptions)
    assert DetectorOptions(stereo=None).stereo is None
    with pytest.raises(ValueError, match="detector.stereo"):
        DetectorOptions(stereo={"support": 0.5})


def test_a_pair_is_scaled_to_its_mean_metric_size():
    rig = default_rig()
    a, b = rig[rig.names[0]], rig[rig.names[1]]
    p = (0.05, 0.2, 0.5)
    box_a, box_b = _box_of(a, p, 0.18), _box_of(b, p, 0.18)
    c, half = 0.5 * (box_b[:2] + box_b[2:]), 0.5 * 1.3 * (box_b[2:] - box_b[:2])
    big_b = np.concatenate([c - half, c + half])  # 1.3 x the metric size in camera b
    views = [_view(a, [box_a], [0.9], [0.5]), _view(b, [big_b], [0.9], [0.5])]
    args = ([v[0] for v in views], [v[1] for v in views], [v[2] for v in views])
    fused, pairs = fuse_views(*args, StereoOptions())
    assert pairs == [(0, 0, 1, 0)]
    side = [f.box[0, 2] - f.box[0, 0] for f in fused]
    assert side[0] / (box_a[2] - box_a[0]) == pytest.approx(np.sqrt(1.3), rel=0.03)
    assert side[1] / (big_b[2] - big_b[0]) == pytest.approx(1 / np.sqrt(1.3), rel=0.03)
    for f, v in zip(fused, views, strict=True):  # centres stay
        assert np.allclose(f.box[0, :2] + f.box[0, 2:], v[0].box[0, :2] + v[0].box[0, 2:])
    kept, _ = fuse_views(*args, StereoOptions(share_size=False))
    assert np.allclose(kept[1].box, big_b[None])


def test_a_lone_candidate_outside_the_other_cameras_view_keeps_its_score():
    rig = default_rig()
    a, b = rig[rig.names[0]], rig[rig.names[1]]
    # far to the left camera's side: at 0.2-0.8 m its ray leaves the right camera's image
    p = np.array([-0.6, 0.1, 0.25])
    box = _box_of(a, p, 0.18)
    far = _box_of(b, (0.1, 0.25, 0.5), 0.18)
    cands = [Candidates(np.array([0.6]), np.array([0.5]), box[None]),
             Candidates(np.array([0.7]), np.array([0.5]), far[None])]  # fmt: skip
    fused, pairs = fuse_views(
        cands, [a.camera, b.camera], [a.T_rig_cam, b.T_rig_cam], StereoOptions()
    )
    assert pairs == [] and fused[0].score[0] == pytest.approx(0.6)
    assert fused[1].score[0] == pytest.approx(0.7 * StereoOptions().lone_factor)


def _centre_and_side(box):
    box = np.asarray(box, float)
    return 0.5 * (box[:2] + box[2:]), box[2] - box[0]


@pytest.mark.parametrize("point", [(-0.15, 0.2, 0.35), (0.1, 0.25, 0.6), (0.02, 0.1, 0.9)])
def test_a_hand_one_camera_found_is_proposed_where_the_other_sees_it(point):
    rig = default_rig()
    a, b = rig[rig.names[0]], rig[rig.names[1]]
    opt = StereoOptions()
    cams, ts = [a.camera, b.camera], [a.T_rig_cam, b.T_rig_cam]
    empty = Candidates(np.zeros(0), np.zeros(0), np.zeros((0, 4)))
    for size, tol in ((opt.proposal_size_m, 0.03), (1.25 * opt.proposal_size_m, 0.15)):
        found = Candidates(np.array([0.8]), np.array([0.3]), _box_of(a, point, size)[None])
        got = proposals([found, empty], cams, ts, opt)
        assert [v for v, _ in got] == [1]
        (c, side), (c_true, side_true) = (
            _centre_and_side(got[0][1]),
            _centre_and_side(_box_of(b, point, size)),
        )
        # at the assumed size it lands on the hand; a hand 1.25 x larger is nearer than its
        # box says, yet the disparity (baseline / hand size) moves it by a fraction of a box
        assert np.linalg.norm(c - c_true) <= tol * side_true
        assert side == pytest.approx(side_true, rel=0.05)
        # proposed the other way round, from camera b
        back = proposals([empty, replace_box(found, _box_of(b, point, size))], cams, ts, opt)
        assert [v for v, _ in back] == [0]


def replace_box(c, box):
    return Candidates(c.score, c.p_left, np.asarray(box, float)[None])


def test_nothing_is_proposed_for_a_paired_weak_or_unseen_candidate():
    rig = default_rig()
    a, b = rig[rig.names[0]], rig[rig.names[1]]
    opt = StereoOptions()
    cams, ts = [a.camera, b.camera], [a.T_rig_cam, b.T_rig_cam]
    p = (0.05, 0.2, 0.45)
    box_a, box_b = _box_of(a, p, 0.18), _box_of(b, p, 0.18)
    hand_a = Candidates(np.array([0.8]), np.array([0.5]), box_a[None])
    hand_b = Candidates(np.array([0.7]), np.array([0.5]), box_b[None])
    assert proposals([hand_a, hand_b], cams, ts, opt) == []  # each camera has the hand
    weak = Candidates(np.array([opt.propose_from - 0.05]), np.array([0.5]), box_a[None])
    empty = Candidates(np.zeros(0), np.zeros(0), np.zeros((0, 4)))
    assert proposals([weak, empty], cams, ts, opt) == []  # under propose_from
    assert proposals([hand_a, empty], cams, ts, StereoOptions(propose_from=None)) == []
    # far to the left camera's side: the right camera does not see where it would be
    side = Candidates(np.array([0.9]), np.array([0.5]), _box_of(a, (-0.6, 0.1, 0.25), 0.18)[None])
    assert proposals([side, empty], cams, ts, opt) == []
    # at most max_proposals of a view, best first
    three = Candidates(np.array([0.9, 0.8, 0.7]), np.full(3, 0.5), np.stack([box_a] * 3))
    assert len(proposals([three, empty], cams, ts, StereoOptions(max_proposals=2))) == 2
    with pytest.raises(ValueError, match="propose_from"):
        StereoOptions(propose_from=1.5)
    with pytest.raises(ValueError, match="max_proposals"):
        StereoOptions(max_proposals=0)
