"""The hand verifier (issue 25): upright full-resolution patches about the detector's candidates,
their labels, the network's training and export, and its refinement of a frame's candidates."""

import json

import cv2
import numpy as np
import pytest

from direg3d.detector.decode import Candidates, box_iou
from direg3d.detector.patches import (
    PATCH_SIZE,
    box_targets,
    cut_patch,
    jittered_boxes,
    match_hands,
    patch_affine,
    refined_boxes,
)


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
@pytest.mark.parametrize("side", [20.0, 150.0])
def test_a_patch_shows_the_pixels_its_affine_maps_there(turns, side, rng):
    # a bright dot inside a box: the patch has it where the affine says, and the upright patch is
    # the unrotated one turned by cv2.rotate
    image = np.zeros((480, 640), np.uint8)
    box = np.array([300.0, 200.0, 300.0 + side, 200.0 + side])
    dot = box[:2] + side * np.array([0.3, 0.7])
    cv2.circle(image, tuple(int(round(v)) for v in dot), max(2, int(side / 12)), 255, -1)
    patch = cut_patch(image, box, turns)
    assert patch.shape == (PATCH_SIZE, PATCH_SIZE) and patch.dtype == np.uint8
    a = patch_affine(box, turns)
    where = a[:, :2] @ dot + a[:, 2]
    ys, xs = np.nonzero(patch > 128)
    assert np.hypot(xs.mean() - where[0], ys.mean() - where[1]) < 1.0
    # the box centre is the patch centre, within the half raw pixel of the window's rounding
    c = a[:, :2] @ (0.5 * (box[:2] + box[2:])) + a[:, 2]
    assert np.allclose(c, 0.5 * (PATCH_SIZE - 1), atol=0.5 * np.hypot(*a[0, :2]) + 1e-9)


def test_a_magnifying_patch_equals_opencvs_warp_with_its_affine(rng):
    image = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    image = cv2.GaussianBlur(image, (0, 0), 3)  # smooth: bilinear sampling is well defined
    box = np.array([100.0, 120.0, 128.0, 148.0])  # 28 px * 1.6 context < 64: magnified
    for turns in (0, 1):
        a = patch_affine(box, turns)
        ref = cv2.warpAffine(image, a, (PATCH_SIZE, PATCH_SIZE), flags=cv2.INTER_LINEAR)
        got = cut_patch(image, box, turns)
        inner = (slice(2, -2), slice(2, -2))
        assert np.abs(got[inner].astype(int) - ref[inner]).mean() < 1.5


def test_a_patch_past_the_image_edge_is_black_there():
    image = np.full((480, 640), 200, np.uint8)
    patch = cut_patch(image, np.array([-40.0, -40.0, 40.0, 40.0]), 0)
    assert patch[0, 0] == 0 and patch[-1, -1] == 200


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
def test_box_targets_and_refined_boxes_invert_each_other(turns, rng):
    hand = np.array([[310.0, 190.0, 370.0, 250.0]])
    boxes = jittered_boxes(rng, hand[0], 20)
    hands = np.repeat(hand, 20, 0)
    affines = np.stack([patch_affine(b, turns) for b in boxes])
    t = box_targets(boxes, hands, affines)
    assert np.isfinite(t).all()
    back = refined_boxes(boxes, t, affines)
    assert np.allclose(back, hands, atol=1e-3)
    # a box already on the hand has zero targets, within the window's rounding (half a raw px)
    t0 = box_targets(hand, hand, patch_affine(hand[0], turns)[None])
    assert np.allclose(t0, 0, atol=0.5 / 60 + 1e-6)


def test_match_hands_takes_the_best_overlapping_side():
    hands = np.array([[0.0, 0.0, 10.0, 10.0], [np.nan] * 4])
    iou, side = match_hands(np.array([[0.0, 0.0, 10.0, 10.0], [50.0, 50.0, 60.0, 60.0]]), hands)
    assert np.allclose(iou, [1.0, 0.0]) and list(side) == [0, -1]


def test_patches_are_stored_with_labels_and_global_frame_numbers(tmp_path):
    pytest.importorskip("numba")
    from direg3d.detector.patch_data import SOURCE_DETECTOR, SOURCE_JITTER, SOURCE_RANDOM
    from direg3d.synth.cli import SynthCommand, run
    from direg3d.synth.dataset import SynthDataset

    card = run(
        SynthCommand(
            out=tmp_path / "d", frames=16, seed=4, workers=1, frames_per_shard=8,
            verifier_patches=True,
        )
    )  # fmt: skip
    from direg3d.synth.sharded import ShardedArray

    d = SynthDataset(tmp_path / "d")
    assert isinstance(d["patch_image"], ShardedArray)  # read on demand, like the crops
    n = d["patch_frame"].shape[0]
    assert card["patches"] == n > 0 and card["verifier_patches"] is not None
    assert d["patch_image"].shape == (n, PATCH_SIZE, PATCH_SIZE)
    frames = np.asarray(d["patch_frame"])
    assert frames.min() >= 0 and frames.max() == 15 and (np.diff(frames) >= 0).all()
    src, iou = np.asarray(d["patch_source"]), np.asarray(d["patch_iou"])
    assert set(np.unique(src)) <= {SOURCE_DETECTOR, SOURCE_JITTER, SOURCE_RANDOM}
    assert np.median(iou[src == SOURCE_JITTER]) > 0.5  # jittered about the hand
    assert np.median(iou[src == SOURCE_RANDOM]) < 0.1
    side = np.asarray(d["patch_side"])
    on = iou > 0
    assert (side[on] >= 0).all() and (side[~on] == -1).all()
    # the stored side is the hand's: a patch matched to a hand has that hand's side in the frame
    hs, hf = np.asarray(d["hand_side"]), np.asarray(d["hand_frame"])
    for i in np.flatnonzero(on)[:20]:
        assert side[i] in hs[hf == frames[i]]
    # the same seed without patches gives the same frames
    run(SynthCommand(out=tmp_path / "e", frames=16, seed=4, workers=1, frames_per_shard=8))
    e = SynthDataset(tmp_path / "e")
    assert np.array_equal(np.asarray(e["crop_image"][:5]), np.asarray(d["crop_image"][:5]))


# ----------------------------------------------------------------- network, training, export
@pytest.fixture(scope="module")
def small_verifier(tmp_path_factory):
    pytest.importorskip("torch")
    pytest.importorskip("numba")
    from direg3d.detector.verifier_train import VerifierTrainConfig, train
    from direg3d.synth.cli import SynthCommand, run

    root = tmp_path_factory.mktemp("verifier")
    run(
        SynthCommand(
            out=root / "data", frames=24, seed=31, workers=1, frames_per_shard=12,
            verifier_patches=True, store_frames=True, detector_frames=True,
        )
    )  # fmt: skip
    summary = train(
        VerifierTrainConfig(
            data=(root / "data",), out=root / "run", steps=12, batch_size=32, val_every=6,
            widths=(4, 8, 8, 8), head="flat", val_share=0.2, warmup_steps=2,
        )
    )  # fmt: skip
    return {"root": root, "data": root / "data", "ckpt": root / "run" / "verifier.pt",
            "summary": summary}  # fmt: skip


def test_training_writes_a_loadable_checkpoint_with_held_out_figures(small_verifier):
    from direg3d.detector.verifier_train import load_verifier

    net, extra = load_verifier(small_verifier["ckpt"])
    assert net.widths == (4, 8, 8, 8) and net.head_kind == "flat"
    best = small_verifier["summary"]["best"]
    for k in ("hand_accuracy", "detector_hand_accuracy", "side_accuracy", "box_iou_before"):
        assert k in best and 0 <= best[k] <= 1
    log = (small_verifier["root"] / "run" / "log.jsonl").read_text().splitlines()
    assert any("val" in json.loads(line) for line in log)


@pytest.mark.parametrize("head", ["mean", "flat"])
def test_a_checkpoint_builds_the_same_network_again(head, tmp_path, rng):
    torch = pytest.importorskip("torch")
    from direg3d.detector.verifier_network import HandVerifierNet
    from direg3d.detector.verifier_train import load_verifier, save_verifier

    net = HandVerifierNet((4, 8, 8, 8), head).eval()
    with torch.no_grad():
        net.head.bias.normal_() if head == "mean" else net.head[-1].bias.normal_()
    save_verifier(tmp_path / "v.pt", net, {})
    again, _ = load_verifier(tmp_path / "v.pt")
    x = torch.as_tensor(rng.integers(0, 256, (3, 1, PATCH_SIZE, PATCH_SIZE), dtype=np.uint8))
    assert again.arch() == {"widths": [4, 8, 8, 8], "head": head}
    with torch.no_grad():
        assert torch.allclose(again(x), net(x))
    if head == "mean":  # a checkpoint from before the head was a choice has the global average
        ck = torch.load(tmp_path / "v.pt", weights_only=True)
        del ck["head"]
        torch.save(ck, tmp_path / "old.pt")
        assert load_verifier(tmp_path / "old.pt")[0].head_kind == "mean"


def test_an_unknown_head_is_refused():
    pytest.importorskip("torch")
    from direg3d.detector.verifier_network import HandVerifierNet

    with pytest.raises(ValueError, match="head: expected one of"):
        HandVerifierNet(head="max")


def test_a_foreign_checkpoint_is_refused(tmp_path):
    torch = pytest.importorskip("torch")
    from direg3d.detector.verifier_train import load_verifier

    torch.save({"kind": "direg3d-detector"}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not a direg3d verifier"):
        load_verifier(tmp_path / "x.pt")


def test_augment_flips_swap_the_side_and_the_x_offset(rng):
    torch = pytest.importorskip("torch")
    from direg3d.detector.verifier_train import augment

    images = torch.zeros(64, PATCH_SIZE, PATCH_SIZE, dtype=torch.uint8)
    images[:, :, :8] = 255  # a bright left edge
    side = np.zeros(64, np.int8)
    side[::2] = -1
    target = np.tile(np.float32([0.2, 0.1, 0.0]), (64, 1))
    x, s, t = augment(rng, images, side, target)
    flipped = x[:, 0, :, -4].mean((1,)) > 100  # the bright edge went right
    f = flipped.numpy()
    assert f.any() and (~f).any()
    assert np.all(s[f & (side == 0)] == 1) and np.all(s[side == -1] == -1)
    assert np.allclose(t[f, 0], -0.2) and np.allclose(t[~f, 0], 0.2)


def test_export_matches_torch_int8_stays_close_and_carries_its_choices(small_verifier):
    from direg3d.detector.verifier_export import export_verifier
    from direg3d.detector.verify import HandVerifier

    out = small_verifier["root"] / "export"
    rep = export_verifier(
        small_verifier["ckpt"], out, True, small_verifier["data"],
        threshold_data=small_verifier["data"], threads=1,
    )  # fmt: skip
    assert rep["fp32_vs_torch_max_abs"] < 1e-3
    assert rep["int8_vs_fp32_max_abs"] < 1.0
    v = HandVerifier(out / "verifier_int8.onnx", threads=1)
    assert v.threshold == rep["threshold"] and v.quantization is not None
    assert v.options.score_weight == rep["options"]["score_weight"]
    small_verifier["int8"] = out / "verifier_int8.onnx"


def test_refine_combines_scores_and_sides_moves_boxes_and_drops_duplicates(
    tmp_path, constant_verifier
):
    from direg3d.detector.verify import HandVerifier, VerifierOptions

    path = constant_verifier(tmp_path, 4.0, 6.0, (0.1, 0.0, 0.0))
    image = np.zeros((480, 640), np.uint8)
    boxes = np.array([[100.0, 100.0, 150.0, 150.0], [103.0, 100.0, 153.0, 150.0]])
    cand = Candidates(np.array([0.6, 0.5]), np.array([0.1, 0.2]), boxes)
    opts = VerifierOptions(score_weight=0.5, detector_side_weight=0.0)
    (got,) = HandVerifier(path, 1, opts).refine([image], [0], [cand])
    # one box: both moved alike and still overlap, so the weaker is that hand again
    assert len(got) == 1
    expect = 1 / (1 + np.exp(-(0.5 * np.log(0.6 / 0.4) + 0.5 * 4.0)))
    assert got.score[0] == pytest.approx(expect)
    assert got.p_left[0] == pytest.approx(1 / (1 + np.exp(-6.0)))
    # moved 0.1 box right (within the window's half-pixel rounding), not down, the same size
    assert got.box[0][0] == pytest.approx(100.0 + 0.1 * 50.0, abs=0.6)
    assert got.box[0][1] == pytest.approx(100.0, abs=0.6)
    assert got.box[0][2] - got.box[0][0] == pytest.approx(50.0)
    # score weight 0 and no refinement: the detector's score and box stand
    opts = VerifierOptions(score_weight=0.0, detector_side_weight=1.0, refine_boxes=False)
    (kept,) = HandVerifier(path, 1, opts).refine([image], [0], [cand])
    assert kept.score[0] == pytest.approx(0.6) and np.allclose(kept.box[0], boxes[0])
    assert box_iou(kept.box[0], boxes[0]) == pytest.approx(1.0)
    # no candidates: nothing to run
    empty = Candidates(np.zeros(0), np.zeros(0), np.zeros((0, 4)))
    assert len(HandVerifier(path, 1).refine([image], [0], [empty])[0]) == 0


def test_a_proposed_box_becomes_a_candidate_where_the_verifier_sees_a_hand(
    tmp_path, constant_verifier
):
    from direg3d.detector.verify import HandVerifier, VerifierOptions

    image = np.zeros((480, 640), np.uint8)
    found = Candidates(np.array([0.8]), np.array([0.3]), np.array([[100.0, 100.0, 150.0, 150.0]]))
    empty = Candidates(np.zeros(0), np.zeros(0), np.zeros((0, 4)))
    proposed = [(1, np.array([300.0, 200.0, 360.0, 260.0]))]
    opts = VerifierOptions(score_weight=0.5, proposal_prior=0.4)
    yes = HandVerifier(constant_verifier(tmp_path, 4.0, -6.0, (0.1, 0.0, 0.0)), 1, opts)
    got = yes.propose([image, image], [0, 0], [found, empty], proposed)
    assert got[0] is found and len(got[1]) == 1
    expect = 1 / (1 + np.exp(-(0.5 * np.log(0.4 / 0.6) + 0.5 * 4.0)))
    assert got[1].score[0] == pytest.approx(expect)
    assert got[1].p_left[0] == pytest.approx(1 / (1 + np.exp(6.0)))  # the verifier's side alone
    assert got[1].box[0][0] == pytest.approx(300.0 + 0.1 * 60.0, abs=0.6)  # its box
    # proposed again onto that candidate: the hand is there already
    again = yes.propose([image, image], [0, 0], got, proposed)
    assert len(again[1]) == 1
    # a verifier that sees no hand there adds nothing, nor does a keep above the score
    (tmp_path / "no").mkdir()
    no = HandVerifier(constant_verifier(tmp_path / "no", -4.0, 0.0), 1, opts)
    assert len(no.propose([image, image], [0, 0], [found, empty], proposed)[1]) == 0
    strict = HandVerifier(yes.path, 1, VerifierOptions(score_weight=0.5, proposal_keep=0.95))
    assert len(strict.propose([image, image], [0, 0], [found, empty], proposed)[1]) == 0
    with pytest.raises(ValueError, match="proposal_keep"):
        VerifierOptions(proposal_keep=1.0)


def test_a_verifier_that_says_no_hand_silences_the_detector(
    tmp_path, small_verifier, constant_verifier
):
    from direg3d.detector.evaluate import evaluate_detector
    from direg3d.detector.verify import HandVerifier, VerifierOptions
    from direg3d.synth.dataset import SynthDataset

    pytest.importorskip("numba")
    from direg3d.assets import shipped_detector

    data = SynthDataset(small_verifier["data"])
    no = HandVerifier(constant_verifier(tmp_path, -30.0, 0.0), 1, VerifierOptions(score_weight=1.0))
    rep = evaluate_detector(shipped_detector(), data, threads=1, verifier=no, threshold=0.3)
    assert rep["true_positives"] == 0 and rep["false_hands"] == 0
    assert rep["verifier"]["options"]["score_weight"] == 1.0
    plain = evaluate_detector(shipped_detector(), data, threads=1, threshold=0.3)
    assert plain["true_positives"] > 0


def test_verifier_options_and_files_refuse_bad_values(tmp_path, small_export):
    from direg3d.detector.verify import HandVerifier, VerifierOptions
    from direg3d.runtime.detector import DetectorOptions

    with pytest.raises(ValueError, match="score_weight"):
        VerifierOptions(score_weight=1.5)
    with pytest.raises(ValueError, match="max_per_view"):
        VerifierOptions(max_per_view=0)
    with pytest.raises(ValueError, match="detector.verifier"):
        DetectorOptions(verifier="yes")
    with pytest.raises(ValueError, match="no such file"):
        HandVerifier(tmp_path / "none.onnx")
    with pytest.raises(ValueError, match="not a direg3d hand verifier"):
        HandVerifier(small_export["fp32"])


@pytest.mark.parametrize("side_check", [False, True])
def test_the_runtime_detects_what_the_evaluation_decodes(small_verifier, side_check):
    """``HandDetector.detect`` with a verifier (and the shipped side check) on a frame's raw
    images gives the boxes and sides that the evaluation's decoding of the same frame (stored
    canvases and frames) gives at the runtime's threshold: one path, so the eval's figures are
    the runtime's."""
    pytest.importorskip("numba")
    check = None
    if side_check:
        from direg3d.assets import DEFAULT_INT8, shipped_side_check
        from direg3d.runtime.session import ModelSession
        from direg3d.runtime.side_check import HandSideCheck, SideCheckOptions, SideCheckWeights

        if shipped_side_check() is None:
            pytest.skip("no shipped side check")
        weights = SideCheckWeights.load(shipped_side_check())
        check = HandSideCheck(ModelSession(DEFAULT_INT8, 1), weights, SideCheckOptions(0.3))
    from direg3d.assets import shipped_detector
    from direg3d.detector.evaluate import decode_dataset, frame_views
    from direg3d.detector.stereo import StereoOptions
    from direg3d.detector.verify import HandVerifier
    from direg3d.geometry import Rig, RigCamera
    from direg3d.runtime.detector import HandDetector, detector_session
    from direg3d.synth.dataset import SynthDataset

    data = SynthDataset(small_verifier["data"])
    verifier = HandVerifier(small_verifier.get("int8") or _fp32(small_verifier), 1)
    session, _ = detector_session(shipped_detector(), 1)
    canvas = np.asarray(data["frame_detector"])
    maps = session.run(None, {"frames": canvas.reshape(-1, 1, *canvas.shape[2:])})[0]
    threshold = 0.5
    scores, boxes = decode_dataset(
        maps, data, StereoOptions(), floor=0.2, verifier=verifier, side_check=check
    )
    t_rig_cam = np.asarray(data["frame_T_rig_cam"])
    compared = 0
    for f in range(canvas.shape[0]):
        rig = Rig(tuple(RigCamera(f"c{k}", data.camera(f, k), t_rig_cam[f, k]) for k in range(2)))
        det = HandDetector(shipped_detector(), rig, 1, threshold, stereo=StereoOptions(),
                           verifier=verifier, side_check=check)  # fmt: skip
        found, _ = det.detect(frame_views(data, f)[0])
        got = {(rig.index(d.camera), ("right", "left").index(d.side)): d for d in found}
        for k in range(2):
            for s in range(2):
                row = f * 2 + k
                keep = scores[row, s] >= threshold
                assert ((k, s) in got) == keep
                if keep:
                    compared += 1
                    assert got[(k, s)].score == pytest.approx(scores[row, s])
                    assert np.allclose(got[(k, s)].box, boxes[row, s])
    assert compared > 0


def _fp32(small_verifier):
    from direg3d.detector.verifier_export import export_verifier

    out = small_verifier["root"] / "export_fp32"
    export_verifier(small_verifier["ckpt"], out, False, small_verifier["data"], threads=1)
    return out / "verifier_fp32.onnx"


def test_flip_averages_a_patch_and_its_mirror_read_as_the_other_side(tmp_path, rng):
    torch = pytest.importorskip("torch")
    from direg3d.contract import VERIFIER_FORMAT_VERSION, VerifierContract
    from direg3d.detector.export import export_graph
    from direg3d.detector.verifier_network import HandVerifierNet
    from direg3d.detector.verify import HandVerifier, VerifierOptions

    torch.manual_seed(0)
    net = HandVerifierNet((4, 8, 8, 8), "flat").eval()
    with torch.no_grad():
        net.head[-1].weight.normal_()  # verdicts that differ from patch to patch
    c = VerifierContract()
    meta = {"format_version": VERIFIER_FORMAT_VERSION, "contract": c.to_json()}
    example = torch.zeros(2, 1, c.patch_size, c.patch_size, dtype=torch.uint8)
    path = export_graph(net, example, ("patches", "verdict"), tmp_path / "v.onnx", meta)
    patches = rng.integers(0, 256, (3, PATCH_SIZE, PATCH_SIZE), dtype=np.uint8)
    mirrored = np.ascontiguousarray(patches[:, :, ::-1])
    sign = np.float32([1, -1, -1, 1, 1])  # hand, left, x offset, y offset, log size
    plain = HandVerifier(path, 1)
    flip = HandVerifier(path, 1, VerifierOptions(flip=True))
    got = flip.verdicts(patches)
    expect = 0.5 * (plain.verdicts(patches) + sign * plain.verdicts(mirrored))
    assert np.allclose(got, expect, atol=1e-5) and not np.allclose(got, plain.verdicts(patches))
    # so a mirrored patch gets the other side and the mirrored offset, the same hand score
    assert np.allclose(flip.verdicts(mirrored), sign * got, atol=1e-5)
