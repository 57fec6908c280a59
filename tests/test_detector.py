"""The built-in hand detector (issue 25): canvas geometry against OpenCV, targets and decoding
round trips, the detection figures on hand-made cases, training, export and the runtime session,
and the tracker's detector policy with a detector session whose maps the test chooses."""

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from direg3d.contract import DetectorContract
from direg3d.detector.decode import box_iou, decode
from direg3d.detector.frames import (
    canvas_affine,
    detector_view,
    invert_affine,
    quarter_turns,
    transform_boxes,
)
from direg3d.detector.metrics import average_precision, detection_report
from direg3d.detector.targets import ImageLabels, square_boxes, target_maps
from direg3d.geometry import default_rig
from direg3d.runtime import Detection, HandTracker, HandTrackerOptions, OneEuroSettings
from direg3d.runtime.detector import DetectorOptions, HandDetector


# ----------------------------------------------------------------------------- canvas geometry
@pytest.mark.parametrize("size", [(640, 480), (1280, 1024), (800, 600), (480, 640)])
@pytest.mark.parametrize("turns", [0, 1, 2, 3])
def test_canvas_affine_maps_raw_pixels_onto_the_canvas(size, turns, rng):
    w, h = size
    img = np.zeros((h, w), np.uint8)
    u, v = int(rng.integers(60, w - 60)), int(rng.integers(60, h - 60))
    img[v - 24 : v + 24, u - 24 : u + 24] = 255  # centre (u - 0.5, v - 0.5)
    canvas, a = detector_view(img, turns)
    ys, xs = np.nonzero(canvas > 127)
    want = a @ np.array([u - 0.5, v - 0.5, 1.0])
    assert np.allclose([xs.mean(), ys.mean()], want, atol=0.6)
    # OpenCV's warpAffine with the same matrix makes the same canvas (up to resampling)
    warped = cv2.warpAffine(img, a, (canvas.shape[1], canvas.shape[0]), flags=cv2.INTER_AREA)
    yw, xw = np.nonzero(warped > 127)
    assert np.allclose([xw.mean(), yw.mean()], want, atol=0.6)
    assert np.allclose(invert_affine(a) @ np.append(want, 1), [u - 0.5, v - 0.5])


def test_quarter_turns_bring_the_headset_down_to_canvas_down():
    rig = default_rig()
    assert [quarter_turns(rc.T_rig_cam) for rc in rig] == [0, 0]
    for deg, turns in ((90, 1), (180, 2), (270, 3), (37, 1), (20, 0), (-100, 3)):
        rolled = rig.rolled(deg)
        got = {quarter_turns(rc.T_rig_cam) for rc in rolled}
        # the image of a camera rolled by +deg shows the world turned by -deg: turning it back
        # takes round(deg / 90) clockwise quarters, or the opposite: either is consistent for
        # every camera of the rig and undoes the roll to within 45 degrees
        assert len(got) == 1
        (k,) = got
        residual = (deg - 90 * k + 180) % 360 - 180
        residual_other = (deg + 90 * k + 180) % 360 - 180
        assert min(abs(residual), abs(residual_other)) <= 45 + 1e-9, (deg, k)
        if deg in (90, 180, 270):
            assert k == turns or (4 - k) % 4 == turns


def test_quarter_turns_make_a_rolled_camera_see_an_upright_canvas(rng):
    """The same scene through a camera and through that camera rolled 90 degrees: the two
    canvases agree (a radial lens rolled about its axis makes the same image turned)."""
    from direg3d.handmodel import HandModel
    from direg3d.synth.dataset import SynthConfig, make_frame

    rig = default_rig()
    model = HandModel.default()
    cam = rig.cameras[0].camera
    # a centred principal point makes the turned image exactly the rolled camera's
    cam = replace(cam, cx=(cam.width - 1) / 2, cy=(cam.height - 1) / 2, width=480, height=480)
    base = type(rig)([replace(rc, camera=cam) for rc in rig])
    canvases = []
    for r in (base, base.rolled(90)):
        fr = make_frame(
            np.random.default_rng(3), model, SynthConfig(rigs=(r,)), None, np.random.default_rng(4)
        )
        turns = quarter_turns(r.cameras[0].T_rig_cam)
        canvases.append(detector_view(fr.views[0].hand_id.astype(np.uint8) + 1, turns)[0])
    a, b = canvases
    assert (a != b).mean() < 0.02


def test_transform_boxes_is_the_box_of_the_mapped_corners():
    a = canvas_affine(640, 480, 1)
    box = np.array([100.0, 50.0, 180.0, 170.0])
    got = transform_boxes(box, a)
    corners = np.array([[100, 50], [180, 50], [180, 170], [100, 170]], float)
    mapped = corners @ a[:, :2].T + a[:, 2]
    assert np.allclose(got, [*mapped.min(0), *mapped.max(0)])


# ------------------------------------------------------------------------ targets and decoding
def _maps_for(boxes, sides, side_logit=8.0):
    """Maps whose decoding is exactly these canvas boxes: +8 heat logits at the centre cells,
    the side channel +-``side_logit`` around them (+ left)."""
    b = np.asarray(boxes, float)[None]
    s = np.asarray(sides, np.int8)[None]
    heat, _, reg, mask = target_maps(b, s, np.ones_like(s, bool))
    logits = np.where(heat == 1, 8.0, -8.0).astype(np.float32)
    side = np.where(reg[:, :1] > 0.5, side_logit, -side_logit) * mask
    return np.concatenate([logits, side, reg[:, 1:]], 1).astype(np.float32)


def test_decode_inverts_the_targets():
    boxes = [[40.0, 30.0, 70.0, 60.0], [100.0, 90.0, 140.0, 130.0]]
    scores, got = decode(_maps_for(boxes, [0, 1]), 0.5)
    assert np.allclose(scores, 1 / (1 + np.exp(-8)))
    assert np.allclose(got[0], boxes, atol=1e-4)
    # the same hands the other way round: the slots follow the side channel
    scores, got = decode(_maps_for(boxes, [1, 0]), 0.5)
    assert np.allclose(got[0], boxes[::-1], atol=1e-4)


def test_decode_keeps_one_box_of_one_hand_and_drops_low_scores():
    maps = _maps_for([[40.0, 30.0, 70.0, 60.0], [41.0, 31.0, 71.0, 61.0]], [0, 1])
    scores, boxes = decode(maps, 0.5)
    assert (scores[0] > 0).sum() == 1 and np.isnan(boxes[0][scores[0] == 0]).all()
    maps[0, 0][maps[0, 0] > 0] = -3.0
    scores, _ = decode(maps, 0.5)
    assert (scores == 0).all()


def test_decode_gives_two_hands_one_side_each():
    boxes = [[40.0, 30.0, 70.0, 60.0], [100.0, 90.0, 140.0, 130.0]]
    maps = _maps_for(boxes, [0, 1])
    g = maps.shape[-1]
    # the side channel calls both hands right, the second only weakly: it is the left one
    near = maps[0, 1] != 0
    second = np.zeros_like(near)
    second[int(110 // 4) :, :] = True
    maps[0, 1][near & ~second] = -6.0
    maps[0, 1][near & second] = -0.5
    scores, got = decode(maps, 0.5)
    assert (scores > 0.99).all() and np.allclose(got[0], boxes, atol=1e-4)
    # a lone hand takes its likelier side
    one = _maps_for([boxes[0], [np.nan] * 4], [1, -1])
    scores, got = decode(one, 0.5)
    assert scores[0, 0] == 0 and scores[0, 1] > 0.99 and g == 40


def test_targets_ignore_small_hands_and_square_boxes():
    sq = square_boxes(np.array([10.0, 20.0, 30.0, 60.0]))
    assert np.allclose(sq, [-4.0, 16.0, 44.0, 64.0])  # 1.2 x 40, centred on (20, 40)
    heat, weight, reg, mask = target_maps(
        np.array([[[40.0, 30.0, 70.0, 60.0], [100.0, 100.0, 120.0, 120.0]]]),
        np.array([[1, 0]], np.int8),
        np.array([[True, False]]),
    )
    assert heat[0, 0].max() == 1 and mask.sum() == 9  # 3x3 cells, the small hand ignored
    assert (reg[0, 0][mask[0, 0] > 0] == 1).all()  # side: left
    assert weight[0, 0, 110 // 4, 110 // 4] == 0 and weight[0, 0, 0, 0] == 1


# --------------------------------------------------------------------------------- the figures
def _labels(boxes, sides, required, empty=None, frames=None):
    boxes = np.asarray(boxes, float)
    n = len(boxes)
    return ImageLabels(
        boxes,
        np.full_like(boxes, np.nan),
        np.asarray(sides, np.int8),
        np.asarray(required, bool),
        np.arange(n, dtype=np.int32) if frames is None else np.asarray(frames, np.int32),
        np.zeros(n, np.int32),
        np.zeros(n, bool) if empty is None else np.asarray(empty, bool),
    )


def test_detection_report_counts_hits_misses_sides_and_empty_frames():
    nan = [np.nan] * 4
    a, b = [0.0, 0, 100, 100], [200.0, 200, 260, 260]
    labels = _labels(
        [[a, b], [a, nan], [nan, nan], [[300.0, 300, 310, 310], nan]],
        [[0, 1], [-1, -1], [-1, -1], [0, -1]],
        [[True, True], [False, False], [False, False], [False, False]],
        empty=[False, False, True, False],
    )
    labels = replace(labels, side=np.array([[0, 1], [0, -1], [-1, -1], [0, -1]], np.int8))
    labels = replace(labels, required=np.array([[1, 1], [1, 0], [0, 0], [0, 0]], bool))
    scores = np.array([[0.9, 0.8], [0.0, 0.7], [0.6, 0.0], [0.9, 0.0]])
    boxes = np.full((4, 2, 4), np.nan)
    boxes[0, 0], boxes[0, 1] = [2, 2, 100, 100], [200, 200, 262, 262]  # two hits
    boxes[1, 1] = [0, 0, 100, 100]  # a hit, of the wrong side
    boxes[2, 0] = [10, 10, 50, 50]  # a false hand in an empty frame
    boxes[3, 0] = [298, 298, 312, 312]  # on an ignored hand: neither way
    rep = detection_report(scores, boxes, labels, 0.5)
    assert rep["required_hands"] == 3 and rep["true_positives"] == 3
    assert rep["false_hands"] == 1
    assert rep["recall_iou50"] == 1.0 and rep["precision_iou50"] == 0.75
    assert rep["side_accuracy"] == pytest.approx(2 / 3)
    assert rep["false_hands_per_1000_empty_frames"] == 1000.0
    assert 0 < rep["ap50"] <= 1


def test_average_precision_of_perfect_and_of_worthless_detections():
    assert average_precision(np.array([0.9, 0.8]), np.array([1, 1]), 2) == 1.0
    assert average_precision(np.array([0.9, 0.8]), np.array([0, 0]), 2) == 0.0
    # a false hand ranked above one of two hits: AP = 1/2 * 1 + 1/2 * 2/3
    ap = average_precision(np.array([0.9, 0.8, 0.7]), np.array([1, 0, 1]), 2)
    assert ap == pytest.approx(0.5 + 0.5 * 2 / 3)


def test_box_iou():
    assert box_iou([0, 0, 10, 10], [0, 0, 10, 10]) == 1
    assert box_iou([0, 0, 10, 10], [5, 0, 15, 10]) == pytest.approx(50 / 150)
    assert box_iou([0, 0, 10, 10], [20, 20, 30, 30]) == 0
    # one pair (Python floats) gives exactly what the broadcast path gives, NaN and inf too
    from direg3d.detector.decode import box_cover

    rng = np.random.default_rng(4)
    pairs = rng.uniform(-20, 120, (400, 2, 4))
    pairs[::7, 1] = pairs[::7, 0] + rng.uniform(-3, 3, (len(pairs[::7]), 4))
    pairs[::11, 0, 2] = np.nan
    pairs[::13, 1, 3] = np.inf
    for a, b in pairs:
        for f in (box_iou, box_cover):
            one, many = f(a, b), f(a[None], b[None])[0]
            assert one == many or (np.isnan(one) and np.isnan(many))


# ------------------------------------------------------------------ training, export, session
def test_merges_compute_the_concatenated_1x1_blocks_in_training_and_out_of_it():
    torch = pytest.importorskip("torch")
    from direg3d.detector.network import HandDetectorNet

    torch.manual_seed(0)
    net = HandDetectorNet((4, 6, 8, 10, 5))
    for m in net.modules():  # BN statistics and affine terms away from their identity
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)

    def reference(x):  # the blocks on cat([fine, up(coarse)]), as first written
        x = x.float() / 255.0
        x4 = net.stage4(net.stem(x))
        x8 = net.stage8(x4)
        x16 = net.stage16(x8)
        x16 = x16 + net.up(net.stage32(x16))
        f8 = net.merge8(torch.cat([x8, net.up(x16)], 1))
        f4 = net.merge4(torch.cat([x4, net.up(f8)], 1))
        return net.head(net.neck(f4))

    x = torch.randint(0, 256, (3, 1, 64, 64), dtype=torch.uint8)
    for training in (False, True):
        net.train(training)
        with torch.no_grad():
            torch.testing.assert_close(net(x), reference(x), atol=1e-5, rtol=1e-5)


def test_training_writes_a_loadable_checkpoint_and_its_log(small_detector):
    from direg3d.detector.train import load_detector

    s = small_detector["summary"]
    assert s["best"] is not None and {"recall_iou50", "ap50"} <= set(s["best"])
    net, extra = load_detector(small_detector["checkpoint"])
    assert net.widths == (4, 8, 8, 8, 8) and extra["val"]["step"] in (6, 12)
    log = (small_detector["root"] / "run" / "log.jsonl").read_text().splitlines()
    assert any("val" in json.loads(line) for line in log)


def test_a_detector_of_another_canvas_size_trains_exports_and_runs(small_detector, tmp_path):
    """Canvas 128 instead of 160: its data, a run fine-tuned from the 160 checkpoint, the export
    (its contract names 128), the runtime on raw frames; a set stored at one size serves a
    detector of another from its raw frames, and one without them is refused by name."""
    from direg3d.contract import check_canvas_size
    from direg3d.detector.export import export_detector
    from direg3d.detector.frames import dataset_canvases
    from direg3d.detector.train import DetectorTrainConfig, load_detector, load_images, train
    from direg3d.runtime.detector import detector_session
    from direg3d.synth.cli import SynthCommand, run
    from direg3d.synth.dataset import SynthDataset

    run(SynthCommand(tmp_path / "d", 6, 33, 1, 6, store_frames=True, detector_frames=True,
                     detector_size=128))  # fmt: skip
    data = SynthDataset(tmp_path / "d")
    assert data["frame_detector"].shape[1:] == (2, 128, 128)
    stored, aff = dataset_canvases(data, 128)
    rebuilt, aff160 = dataset_canvases(data, 160)  # from the raw frames
    cams, t = data.camera(2, 1), np.asarray(data["frame_T_rig_cam"][2, 1])
    raw = np.asarray(data["frame_images"][2, 1])[: cams.height, : cams.width]
    want, want_aff = detector_view(np.ascontiguousarray(raw), quarter_turns(t), 160)
    assert np.array_equal(rebuilt[2][1], want) and np.allclose(aff160[2, 1], want_aff)
    assert np.array_equal(np.asarray(stored[2][1]), detector_view(raw, quarter_turns(t), 128)[0])
    with pytest.raises(ValueError, match="no raw frames.*--detector-size 128"):
        dataset_canvases(small_detector["data"], 128)
    with pytest.raises(ValueError, match="one run trains one canvas size"):
        load_images((tmp_path / "d", small_detector["root"] / "data"))
    with pytest.raises(ValueError, match="multiple of 32"):
        check_canvas_size(100)

    cfg = DetectorTrainConfig(data=(tmp_path / "d",), out=tmp_path / "run", steps=3,
                              batch_size=4, val_every=3, warmup_steps=1, val_share=0.3,
                              widths=(4, 8, 8, 8, 8), init=small_detector["checkpoint"])  # fmt: skip
    assert train(cfg)["canvas_size"] == 128
    assert load_detector(tmp_path / "run" / "detector.pt")[0].canvas_size == 128
    rep = export_detector(tmp_path / "run" / "detector.pt", tmp_path / "onnx", False,
                          tmp_path / "d", tmp_path / "d", threshold_data=tmp_path / "d")  # fmt: skip
    assert rep["fp32_vs_torch_max_abs"] < 1e-3 and "fp32" in rep["test"]
    session, contract = detector_session(tmp_path / "onnx" / "detector_fp32.onnx", 1)
    assert contract.canvas_size == 128 and contract.grid == 32
    rig = default_rig()
    det = HandDetector(tmp_path / "onnx" / "detector_fp32.onnx", rig, threshold=0.05)
    frames = [cv2.resize(np.asarray(data["frame_images"][0, k]), (rc.camera.width,
              rc.camera.height), interpolation=cv2.INTER_AREA) for k, rc in enumerate(rig)]  # fmt: skip
    found, maps = det.detect(frames)
    assert maps.shape == (2, 5, 32, 32) and len(found) <= 4


def test_augment_flips_the_frames_part_of_the_canvas_and_swaps_the_sides():
    torch = pytest.importorskip("torch")
    from direg3d.detector.train import augment

    class Fixed:  # flip the first canvas only; no gain, gamma or noise
        def random(self, n):
            return np.array([0.1, 0.9])

        def normal(self, mean, sd, shape):
            return np.zeros(shape)

        def uniform(self, lo, hi, shape):
            return np.zeros(shape)

    img = np.random.default_rng(0).integers(0, 255, (2, 160, 160), dtype=np.uint8)
    boxes = np.tile(np.array([[[40.0, 30, 70, 60], [100, 90, 140, 130]]]), (2, 1, 1))
    side = np.tile(np.array([[0, 1]], np.int8), (2, 1))
    req = np.array([[True, False], [True, True]])
    x, b, s, r = augment(Fixed(), torch.from_numpy(img), boxes, side, req, np.array([150, 160]))
    ref = img.astype(np.float32)
    ref[0, :, :150] = img[0, :, 149::-1]  # the black margin past column 150 stays put
    assert x.shape == (2, 1, 160, 160) and np.array_equal(x[:, 0].numpy(), ref)
    # the flipped canvas: x -> 149 - x, and a right hand is now a left one (slots swapped)
    assert np.allclose(b[0], [[9.0, 90, 49, 130], [79, 30, 109, 60]]) and np.allclose(
        b[1], boxes[1]
    )
    assert (
        s[0].tolist() == [0, 1] and r[0].tolist() == [False, True] and r[1].tolist() == [True, True]
    )


def test_a_wall_time_schedule_stops_training_when_its_minutes_are_spent(small_detector, tmp_path):
    from direg3d.detector.train import DetectorTrainConfig, train
    from direg3d.detector.trainer import schedule_done

    root = small_detector["root"]
    cfg = DetectorTrainConfig(
        data=(root / "data",), out=tmp_path / "run", steps=100000, batch_size=4, val_every=100000,
        warmup_steps=1, val_share=0.2, widths=(4, 8, 8, 8, 8), max_minutes=0.01,
    )  # fmt: skip
    s = train(cfg)
    assert 1 <= s["steps_run"] < 100000 and s["wall_s"] < 60
    assert s["best"]["step"] == s["steps_run"]  # the last step is validated and kept
    assert s["device"] in ("cpu", "cuda")
    # the cosine's progress: by steps, or by wall time
    assert schedule_done(replace(cfg, max_minutes=0.0), 50000, 1e9) == 0.5
    assert schedule_done(cfg, 1, 0.3) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="max_minutes"):
        replace(cfg, max_minutes=-1.0)


def test_export_matches_torch_and_int8_stays_close(small_detector):
    rep = small_detector["report"]
    assert rep["fp32_vs_torch_max_abs"] < 1e-3
    assert rep["int8_vs_fp32_heat_max_abs_logit"] < 1.0
    from direg3d.export.quantize import node_counts

    counts = node_counts(small_detector["int8"])
    assert counts["quantized_compute"] >= 10 and counts["quantize_linear"] > 0
    assert rep["macs_per_canvas"] > 0 and set(rep["test"]) == {"fp32", "int8"}


def test_runtime_detector_equals_torch_on_the_same_frames(small_detector):
    import torch

    from direg3d.detector.train import load_detector
    from direg3d.synth.dataset import SynthDataset

    data = SynthDataset(small_detector["root"] / "data")
    rig = default_rig()
    net, _ = load_detector(small_detector["checkpoint"])
    canvas = np.asarray(data["frame_detector"][0])  # (K, S, S): what the runtime must build
    det = HandDetector(small_detector["fp32"], rig, threshold=0.05)
    images = [np.asarray(data["frame_detector"][0][k]) for k in range(2)]  # any uint8 frames
    frames = [cv2.resize(im, (640, 480), interpolation=cv2.INTER_NEAREST) for im in images]
    _, maps = det.detect(frames)
    ref = net(torch.from_numpy(det._batch[:2].copy())).detach().numpy()
    assert np.abs(maps - ref).max() < 1e-3
    assert canvas.shape[1:] == det._batch.shape[2:]


def test_the_threshold_is_chosen_on_held_out_frames_and_travels_with_the_model(small_detector):
    from direg3d.detector.metrics import choose_threshold

    by = {"0.3": {"recall_iou50": 0.9, "precision_iou50": 0.6},
          "0.5": {"recall_iou50": 0.8, "precision_iou50": 0.8},
          "0.6": {"recall_iou50": 0.5, "precision_iou50": 0.9}}  # fmt: skip
    assert choose_threshold(by) == 0.5
    det = HandDetector(small_detector["int8"], default_rig())
    assert det.threshold == small_detector["report"]["threshold"]
    assert HandDetector(small_detector["int8"], default_rig(), threshold=0.7).threshold == 0.7


def test_detector_session_refuses_a_hand_model_and_a_missing_file(small_detector, small_export):
    rig = default_rig()
    with pytest.raises(ValueError, match="not a direg3d hand detector"):
        HandDetector(small_export["fp32"], rig)
    with pytest.raises(ValueError, match="no such file"):
        HandDetector(small_detector["root"] / "nothing.onnx", rig)
    with pytest.raises(ValueError, match="detector.mode"):
        DetectorOptions(mode="sometimes")
    with pytest.raises(ValueError, match="detector.interval"):
        DetectorOptions(interval=-1)


# ------------------------------------------------------------------- the tracker's policy
class _ScriptedSession:
    """An onnxruntime-like detector session whose maps come from a script: per call, canvas
    boxes per (camera index, side index); it records which batch sizes it ran."""

    def __init__(self, rig, script):
        self.contract = DetectorContract()
        self.script = script  # a function: call number -> {(k, side): raw box}
        self.calls = []
        self.rig = rig
        c = self.contract

        class _Meta:
            custom_metadata_map = {"format_version": c.format_version, "contract": c.to_json()}

        class _Io:
            def __init__(self, name, type_, shape):
                self.name, self.type, self.shape = name, type_, shape

        self._meta = _Meta()
        self._in = [_Io("frames", "tensor(uint8)", ["N", 1, c.canvas_size, c.canvas_size])]
        self._out = [_Io("maps", "tensor(float)", ["N", 5, c.grid, c.grid])]
        self.cameras = None  # the camera indices of the next call, set by the test's wrapper

    def get_modelmeta(self):
        return self._meta

    def get_inputs(self):
        return self._in

    def get_outputs(self):
        return self._out

    def run(self, _names, feed):
        n = feed["frames"].shape[0]
        boxes = self.script(len(self.calls))
        self.calls.append(n)
        g = self.contract.grid
        maps = np.full((n, 5, g, g), -8.0, np.float32)
        cams = self.cameras or list(range(n))
        for i, k in enumerate(cams[:n]):
            rc = self.rig.cameras[k]
            a = canvas_affine(rc.camera.width, rc.camera.height, quarter_turns(rc.T_rig_cam))
            for s in range(2):
                if (k, s) in boxes:
                    cb = transform_boxes(np.asarray(boxes[(k, s)], float), a)
                    m = _maps_for([cb, [np.nan] * 4], [s, -1])
                    maps[i, 0] = np.maximum(maps[i, 0], m[0, 0])
                    hit = m[0, 0] > 0
                    maps[i, 1:][:, hit] = m[0, 1:][:, hit]
        return [maps]


@pytest.fixture(scope="module")
def scene(small_export):
    from direg3d.handmodel import HandModel
    from direg3d.synth.dataset import SynthConfig, make_frame

    rig = default_rig()
    rng = np.random.default_rng(7)
    for _ in range(50):
        fr = make_frame(rng, HandModel.default(), SynthConfig(rigs=(rig,)))
        if len({(c["camera"], c["side"]) for c in fr.crops}) == 4:
            break
    boxes = {(c["camera"], c["side"]): tuple(c["box"]) for c in fr.crops}
    frames = {rc.name: v.image for rc, v in zip(rig, fr.views, strict=True)}
    return {"rig": rig, "frames": frames, "boxes": boxes, **small_export}


def _tracker(scene, script, **detector):
    session = _ScriptedSession(scene["rig"], script)
    opts = HandTrackerOptions(
        model_path=scene["fp32"],
        rig=scene["rig"],
        min_confidence=0.0,
        warmup_runs=0,
        filter=OneEuroSettings(enabled=False),
        stereo_scale_gate=None,  # the small test model's views need not agree in scale
        detector=DetectorOptions(
            **{"model_path": scene["fp32"], "verifier_path": None, **detector}
        ),
    )
    return HandTracker(opts, detector_session=session), session


def test_frames_alone_are_tracked_from_the_detectors_boxes(scene):
    tracker, session = _tracker(scene, lambda i: scene["boxes"], interval=3)
    first = tracker.track(scene["frames"], timestamp=0.0)
    assert first.detector_cameras == ("left", "right") and session.calls == [2]
    assert {h.side for h in first.hands} == {"right", "left"}
    assert all(h.from_detector and h.stereo for h in first.hands)
    assert len(first.detections) == 4 and first.timings.detector_ms > 0
    # both hands tracked: the detector waits ``interval`` frames, then looks again
    ran = [tracker.track(scene["frames"], timestamp=0.1 * t).detector_ran for t in (1, 2, 3, 4)]
    assert ran == [False, False, True, False]


def test_passed_detections_take_precedence_and_auto_mode_leaves_the_detector_off(scene):
    dets = [
        Detection(scene["rig"].names[k], ("right", "left")[s], b, 0.9)
        for (k, s), b in scene["boxes"].items()
    ]
    tracker, session = _tracker(scene, lambda i: {})
    res = tracker.track(scene["frames"], dets, 0.0)
    assert not res.detector_ran and session.calls == [] and len(res.hands) == 2
    assert not any(h.from_detector for h in res.hands)
    # "always": it runs beside them, and the passed boxes win for their camera and side
    far = {key: (0.0, 0.0, 60.0, 60.0) for key in scene["boxes"]}
    tracker, session = _tracker(scene, lambda i: far, mode="always")
    res = tracker.track(scene["frames"], dets, 0.0)
    assert res.detector_ran and not any(h.from_detector for h in res.hands)


def test_a_detector_box_on_a_tracked_hand_keeps_that_hands_side(scene):
    right_only = {k: b for k, b in scene["boxes"].items() if k[1] == 0}

    def script(i):  # then the detector calls the right hand "left" too
        return (
            right_only
            if i == 0
            else {**right_only, **{(k, 1): b for (k, _), b in right_only.items()}}
        )

    # (the "left" box over the right track's predicted box is no tracked hand's: the right
    # track is not held under it, ``HandTracker._occluded``)
    tracker, _ = _tracker(scene, script, interval=1)
    first = tracker.track(scene["frames"], timestamp=0.0)
    assert [h.side for h in first.hands] == ["right"]
    second = tracker.track(scene["frames"], timestamp=0.1)
    assert [h.side for h in second.hands] == ["right"]


def test_bad_frames_never_kill_the_tracker(scene):
    tracker, _ = _tracker(scene, lambda i: {} if i < 2 else scene["boxes"])
    rig = scene["rig"]
    noise = {n: np.random.default_rng(1).integers(0, 256, (480, 640), np.uint8) for n in rig.names}
    black = {n: np.zeros((480, 640), np.uint8) for n in rig.names}
    assert tracker.track(noise, timestamp=0.0).hands == ()
    assert tracker.track(black, timestamp=0.1).hands == ()
    with pytest.raises(ValueError, match="frames"):
        tracker.track({"left": np.zeros((10, 10), np.uint8)}, timestamp=0.2)
    assert tracker.track({}, timestamp=0.25).hands == ()  # no frame at all: nothing to do
    res = tracker.track(scene["frames"], timestamp=0.3)
    assert len(res.hands) == 2


def test_shedding_looks_at_one_camera_a_frame(scene):
    tracker, session = _tracker(scene, lambda i: {})
    tracker.budget.level = 1
    names = [tracker.track(scene["frames"], timestamp=0.1 * t).detector_cameras for t in range(4)]
    assert all(len(n) == 1 for n in names) and {n[0] for n in names} == {"left", "right"}
    assert session.calls == [1, 1, 1, 1]


def test_a_right_and_a_left_hand_at_one_wrist_are_one_hand(scene):
    from direg3d.runtime.results import HandResult

    tracker, _ = _tracker(scene, lambda i: {})

    def hand(side, wrist, conf, from_detector=True):
        kps = np.zeros((21, 3)) + wrist
        return HandResult(side, kps, kps, np.full(21, conf), np.zeros(45), np.zeros(10),
                          np.eye(3), ("left",), False, True, 1.0, from_detector)  # fmt: skip

    right, left = hand("right", [0, 0, 0.4], 0.8), hand("left", [0.01, 0, 0.4], 0.6)
    assert [h.side for h in tracker._drop_ghost([right, left])] == ["right"]
    apart = hand("left", [0.1, 0, 0.4], 0.6)
    assert len(tracker._drop_ghost([right, apart])) == 2
    tracked = [hand("right", [0, 0, 0.4], 0.8, False), hand("left", [0.01, 0, 0.4], 0.6, False)]
    assert len(tracker._drop_ghost(tracked)) == 2  # only the detector's boxes make ghosts


def test_a_track_the_detector_stops_boxing_is_dropped_after_unconfirmed_frames(scene):
    def script(i):  # the hands at the first call, then never again
        return scene["boxes"] if i == 0 else {}

    tracker, session = _tracker(scene, script, unconfirmed_frames=2)
    sides = [{h.side for h in tracker.track(scene["frames"], timestamp=0.1 * t).hands}
             for t in range(3)]  # fmt: skip
    # frame 1 follows the predicted boxes; at frame 2 the detector has run twice without them
    assert sides == [{"right", "left"}, {"right", "left"}, set()] and len(session.calls) == 3
    tracker, _ = _tracker(scene, script, unconfirmed_frames=0)  # 0: never dropped
    sides = [len(tracker.track(scene["frames"], timestamp=0.1 * t).hands) for t in range(3)]
    assert sides == [2, 2, 2]
    with pytest.raises(ValueError, match="detector.unconfirmed_frames"):
        DetectorOptions(unconfirmed_frames=-1)


def test_an_old_detector_format_is_refused_with_the_reason():
    from direg3d.contract import DETECTOR_FORMAT_VERSION, detector_format_problem

    assert detector_format_problem(DETECTOR_FORMAT_VERSION) is None
    assert "one centre heatmap per side" in detector_format_problem("direg3d-detector-1")
    assert "expected" in detector_format_problem(None)


def test_verified_tracks_confirm_a_hand_the_detector_stopped_boxing(
    scene, tmp_path, constant_verifier
):
    """``verify_tracks``: where the detector ran but did not box a tracked hand, the verifier
    looks at its predicted box; a hand of its side there is its detection this frame, so the
    track is confirmed (and not dropped after ``unconfirmed_frames``); a hand of the other side
    there confirms nothing. The verifier here sees a left hand in every patch."""
    left_everywhere = constant_verifier(tmp_path, 6.0, 6.0)
    sides = ("right", "left")
    given = [
        Detection(scene["rig"].names[k], sides[s], box, 0.9)
        for (k, s), box in scene["boxes"].items()
    ]

    def run(verify_tracks):
        # the shipped hand model: the predicted boxes must be on the hands
        opts = HandTrackerOptions(
            rig=scene["rig"], min_confidence=0.0, warmup_runs=0,
            filter=OneEuroSettings(enabled=False),
            detector=DetectorOptions(
                model_path=scene["fp32"], unconfirmed_frames=2,
                verifier_path=left_everywhere, verify_tracks=verify_tracks,
            ),
        )  # fmt: skip
        # the hands passed at the first frame; then frames alone, where the detector boxes none
        tracker = HandTracker(opts, detector_session=_ScriptedSession(scene["rig"], lambda i: {}))
        first = tracker.track(scene["frames"], given, timestamp=0.0)
        return [first] + [tracker.track(scene["frames"], timestamp=0.1 * t) for t in (1, 2)]

    plain = run(False)
    assert {h.side for h in plain[0].hands} == {"right", "left"}
    assert plain[1].detector_ran and plain[1].detections == () and plain[2].hands == ()
    verified = run(True)
    later = [d for r in verified[1:] for d in r.detections]
    assert later and all(d.side == "left" for d in later)
    # the left track is confirmed and its boxes are the verifier's; the right one is dropped
    assert [h.side for h in verified[2].hands] == ["left"]
    assert verified[2].hands[0].from_detector
    # a verified box is a hand's: it overlaps the hand's true box of its camera and side
    for d in later:
        truth = scene["boxes"].get((scene["rig"].index(d.camera), sides.index(d.side)))
        if truth is not None:
            assert box_iou(np.array(d.box), np.array(truth)) > 0.3


@pytest.mark.parametrize("one_hand_each", [True, False])
def test_a_new_hand_boxed_as_the_tracked_side_is_the_other_hand(scene, one_hand_each):
    """``one_hand_each``: while only the right hand is tracked, a detector box called "right"
    that lies off it is the left hand appearing (a user has one of each): it starts the left
    track, and the right track stays where it was. Without it, the right track jumps onto the
    other hand and the left one is never tracked."""
    rig = scene["rig"]
    left_as_right = {(k, 0): scene["boxes"][(k, 1)] for k in range(2)}
    opts = HandTrackerOptions(
        rig=rig, min_confidence=0.0, warmup_runs=0, filter=OneEuroSettings(enabled=False),
        detector=DetectorOptions(
            model_path=scene["fp32"], verifier_path=None, side_check=False,
            one_hand_each=one_hand_each,
        ),
    )  # fmt: skip
    session = _ScriptedSession(rig, lambda i: left_as_right)
    tracker = HandTracker(opts, detector_session=session)
    given = [Detection(rig.names[k], "right", scene["boxes"][(k, 0)], 0.9) for k in range(2)]
    first = tracker.track(scene["frames"], given, timestamp=0.0)
    assert [h.side for h in first.hands] == ["right"]
    second = tracker.track(scene["frames"], timestamp=0.1)
    assert second.detector_ran and {d.side for d in second.detections} == {"right"}
    by_side = {h.side: h for h in second.hands}
    moved = np.linalg.norm(by_side["right"].keypoints[0] - first.hands[0].keypoints[0])
    if one_hand_each:
        assert set(by_side) == {"right", "left"}
        assert moved < 0.08  # a wrist 0.7 m away: its depth moves with the box (5 cm here)
        assert by_side["left"].from_detector
        apart = np.linalg.norm(by_side["left"].keypoints[0] - by_side["right"].keypoints[0])
        assert apart > 0.12  # the two hands' wrists are 20 cm apart in this scene
    else:
        assert set(by_side) == {"right"} and moved > 0.12


def _left_boxed_loosely_as_right(scene, **detector):
    """A tracker with both hands of ``scene`` tracked (passed at the first frame), whose
    detector then boxes only the left hand, loosely (1.8x its box: IoU about 0.3 with the left
    track's predicted box, none with the right's), as a right hand; and the first frame's
    wrists by side."""

    def loose(box, f=1.8):
        b = np.asarray(box, float)
        c, h = 0.5 * (b[:2] + b[2:]), 0.5 * f * (b[2:] - b[:2])
        return tuple(np.r_[c - h, c + h])

    rig = scene["rig"]
    left_as_right = {(k, 0): loose(scene["boxes"][(k, 1)]) for k in range(2)}
    opts = HandTrackerOptions(
        rig=rig, min_confidence=0.0, warmup_runs=0, filter=OneEuroSettings(enabled=False),
        detector=DetectorOptions(
            model_path=scene["fp32"], verifier_path=None, side_check=False, **detector
        ),
    )  # fmt: skip
    tracker = HandTracker(opts, detector_session=_ScriptedSession(rig, lambda i: left_as_right))
    given = [
        Detection(rig.names[k], ("right", "left")[s], scene["boxes"][(k, s)], 0.9)
        for k in range(2)
        for s in (0, 1)
    ]
    first = {h.side: h.keypoints[0] for h in tracker.track(scene["frames"], given, 0.0).hands}
    return tracker, first


@pytest.mark.parametrize("rule", [True, False])
def test_a_detector_box_more_over_the_other_tracked_hand_is_that_hand(scene, monkeypatch, rule):
    """Both hands tracked; the detector then boxes the left hand loosely as a right hand. The
    box lies more over the left track than over the right one, so it is the left hand and is
    dropped: the right track stays put. Without the rule (``OTHER_HAND_IOU`` 1) the right
    track jumps onto the left hand."""
    import direg3d.runtime.tracker as tracker_module

    if not rule:
        monkeypatch.setattr(tracker_module, "OTHER_HAND_IOU", 1.0)
    tracker, first = _left_boxed_loosely_as_right(scene)
    second = {h.side: h.keypoints[0] for h in tracker.track(scene["frames"], timestamp=0.1).hands}
    moved = np.linalg.norm(second["right"] - first["right"])
    onto_left = np.linalg.norm(second["right"] - first["left"])
    if rule:
        assert moved < 0.08
    else:
        assert onto_left < moved


def test_a_box_on_the_other_tracked_hand_confirms_that_hand(scene):
    """Both hands tracked; every frame after, the detector boxes only the left hand, loosely,
    as a right hand. That box is the left hand's: it keeps the left track confirmed, and the
    right track, boxed by nothing, is dropped after ``unconfirmed_frames`` (2) runs (before,
    the box confirmed the right track and the left one went). (``hold_occluded`` off: the loose
    box covers half of the right hand's predicted box, and the right track would be held.)"""
    tracker, _ = _left_boxed_loosely_as_right(scene, unconfirmed_frames=2, hold_occluded=0)
    sides = [
        [h.side for h in tracker.track(scene["frames"], timestamp=0.1 * t).hands] for t in (1, 2, 3)
    ]
    assert sides[0] == ["right", "left"] and sides[1] == ["left"] and "left" in sides[2]


@pytest.mark.parametrize("hold", [3, 0])
def test_a_hand_under_the_other_is_held_then_lost_or_found_again(scene, monkeypatch, hold):
    """``hold_occluded``: both hands tracked; the detector then boxes only the left hand for
    four runs, then both again. The right track, under the left hand's box in both cameras
    (here any left box covers it: ``HOLD_COVER`` 0, the scene's hands lie apart), is held at
    its last result, flagged ``occluded``, for ``hold`` frames, then lost, then found again.
    Without holding it follows its predicted boxes, and ``unconfirmed_frames`` (1) drops it at
    once. (``one_hand_each`` off: the test model's predicted boxes are a pixel wide, so with one
    hand tracked its own box would lie off it and be taken for the other hand.)"""
    import direg3d.runtime.tracker as tracker_module

    monkeypatch.setattr(tracker_module, "HOLD_COVER", 0.0)
    left_only = {k: b for k, b in scene["boxes"].items() if k[1] == 1}

    def script(i):
        return scene["boxes"] if i == 0 or i >= 5 else left_only

    tracker, session = _tracker(
        scene, script, hold_occluded=hold, unconfirmed_frames=1, one_hand_each=False
    )
    res = [tracker.track(scene["frames"], timestamp=0.1 * t) for t in range(6)]
    assert len(session.calls) == 6  # the detector ran every frame
    sides = [[h.side for h in r.hands] for r in res]
    first = {h.side: h for h in res[0].hands}
    assert sides[0] == ["right", "left"] and not any(h.occluded for h in res[0].hands)
    if hold:
        assert sides[1:4] == [["right", "left"]] * 3
        for r in res[1:4]:
            right, left = r.hands
            assert right.occluded and not right.from_detection and not left.occluded
            np.testing.assert_array_equal(right.keypoints, first["right"].keypoints)
    else:
        assert sides[1:4] == [["left"]] * 3
    assert sides[4] == ["left"]  # held past its limit (or never held): lost
    back = {h.side: h for h in res[5].hands}
    assert set(back) == {"right", "left"} and back["right"].from_detector
    assert not back["right"].occluded
    with pytest.raises(ValueError, match="detector.hold_occluded"):
        DetectorOptions(hold_occluded=-1)


def test_a_held_hand_at_the_other_hands_wrist_is_lost_and_the_cover_test(scene):
    """A held hand whose wrist lies within ``GHOST_DISTANCE_M`` of the frame's other hand is
    that hand seen twice (a ghost that fell under it): it is lost, not held. And ``box_cover``:
    the share of a box inside another."""
    from direg3d.detector.decode import box_cover
    from direg3d.runtime.results import HandResult

    def hand(side, wrist):
        kps = np.zeros((21, 3)) + wrist
        return HandResult(side, kps, kps, np.full(21, 0.8), np.zeros(45), np.zeros(10),
                          np.eye(3), ("left",), True)  # fmt: skip

    tracker, _ = _tracker(scene, lambda i: {})
    for wrist, kept in (([0.1, 0, 0.4], True), ([0.01, 0, 0.4], False)):
        tracker._last = {"right": hand("right", wrist)}
        out = tracker._hold({"right"}, [hand("left", [0, 0, 0.4])])
        assert [h.side for h in out] == (["right", "left"] if kept else ["left"])
        assert ("right" in tracker._last) == kept
        if kept:
            assert out[0].occluded and not out[0].from_detection
    assert box_cover(np.array([0, 0, 10, 10.0]), (5, 0, 20, 20)) == pytest.approx(0.5)
    assert box_cover(np.array([0, 0, 10, 10.0]), (20, 20, 30, 30)) == 0.0
    assert box_cover(np.array([2, 2, 4, 4.0]), (0, 0, 10, 10)) == 1.0


def test_a_crop_about_a_predicted_box_is_grown_where_it_shows_no_other_hand(scene):
    """``tracking_crop_scale``: the crop cut about a tracked hand's predicted box is that box
    scaled about its centre, unless the scaled box would overlap another side's crop in that
    camera; a passed detection's box is cut as it is; scale 1 leaves predicted boxes alone."""
    from dataclasses import replace

    from direg3d.runtime.results import HandResult

    def hand(side):
        kps = np.zeros((21, 3)) + [0.0, 0.0, 0.4]
        return HandResult(side, kps, kps, np.full(21, 0.8), np.zeros(45), np.zeros(10),
                          np.eye(3), ("left",), True)  # fmt: skip

    rig = scene["rig"]
    images = [scene["frames"][n] for n in rig.names]
    a, b = np.array([280, 200, 320, 240.0]), np.array([400, 300, 440, 340.0])
    touching = np.array([322, 200, 362, 240.0])  # 2 px right of a: scaled, the two overlap
    predicted = {(0, "right"): a, (0, "left"): b, (1, "right"): a, (1, "left"): touching}
    passed = [Detection(rig.names[0], "right", (280, 200, 320, 240), 0.9)]
    tracker, _ = _tracker(scene, lambda i: {})
    f = tracker.options.tracking_crop_scale
    assert f > 1.0
    tracker._last = {"right": hand("right"), "left": hand("left")}
    for given, scale in ((None, f), (passed, f), (None, 1.0)):
        tracker.options = replace(tracker.options, tracking_crop_scale=scale)
        crops = {
            (c.camera, c.side): c for c in tracker._collect(images, given or [], [], (), predicted)
        }
        grown = {key: (c.box[2] - c.box[0]) / 40.0 for key, c in crops.items()}
        for key, c in crops.items():
            np.testing.assert_allclose(
                0.5 * (c.box[:2] + c.box[2:]), 0.5 * (predicted[key][:2] + predicted[key][2:])
            )
        assert grown[(0, "right")] == pytest.approx(1.0 if given or scale == 1.0 else f)
        assert grown[(0, "left")] == pytest.approx(scale)
        assert grown[(1, "right")] == grown[(1, "left")] == pytest.approx(1.0)
        assert crops[(0, "right")].from_detection == bool(given)


def test_a_stereo_result_whose_views_disagree_in_scale_is_no_hand(scene):
    """``stereo_scale_gate``: each view's mono keypoints against the stereo ones in that view's
    frame (view b's: ``R_ab x + t_ab``); a view that puts the hand at twice the stereo scale
    about its camera centre (|log 2| > 0.4) is something that is not a hand, unless the side's
    mono scale is 2 (a hand that size); None turns the gate off."""
    from dataclasses import replace

    rng = np.random.default_rng(3)
    pk = rng.normal([0.0, 0.0, 0.4], 0.03, (21, 3))
    t_ab = np.array([-0.06, 0.0, 0.0])
    stereo_ab = np.r_[np.eye(3).ravel(), t_ab, np.zeros(4)]
    pair = np.array([0, 1])

    tracker, _ = _tracker(scene, lambda i: {})

    def scales(scale_a, scale_b):
        mono = np.stack([pk / scale_a, (pk + t_ab) / scale_b])
        out = {"keypoints": mono, "pair_keypoints": pk[None]}
        return tracker._pair_scales(out, pair, 0, stereo_ab)

    assert HandTrackerOptions.__dataclass_fields__["stereo_scale_gate"].default == 0.4
    tracker.options = replace(tracker.options, stereo_scale_gate=0.4)
    assert not tracker._scale_disagrees("right", scales(1.0, 1.0))
    assert not tracker._scale_disagrees("right", scales(1.0, 1.3))
    assert tracker._scale_disagrees("right", scales(1.0, 2.0))
    assert tracker._scale_disagrees("right", scales(0.5, 1.0))
    tracker._mono_scale = 2.0  # a hand twice the mean (HandTrackerOptions.hand_size_m)
    assert not tracker._scale_disagrees("right", scales(2.0, 2.0))
    assert tracker._scale_disagrees("right", scales(1.0, 1.0))
    tracker._mono_scale = None
    tracker.options = replace(tracker.options, stereo_scale_gate=None)
    assert not tracker._scale_disagrees("right", scales(1.0, 2.0))


@pytest.mark.parametrize("size", [(640, 480), (640, 512), (1280, 1024), (720, 540)])
def test_area_shrink_gives_opencvs_one_area_resize(size):
    from direg3d.detector.frames import _shrunk_size, area_shrink

    rng = np.random.default_rng(sum(size))
    image = rng.integers(0, 256, size[::-1], dtype=np.uint8)
    image[:8, :8] = np.arange(64).reshape(8, 8) % 2 * 255  # blocks whose mean is a tie
    w, h = _shrunk_size(*size, 160)
    expected = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(area_shrink(image, w, h), expected)
