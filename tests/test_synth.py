"""Synthetic data: projections, visibility, mirroring, determinism, reader, crops/metadata."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba")

from direg3d.geometry import default_rig, mirror_image, mirror_points  # noqa: E402
from direg3d.geometry.views import prepare_views, warp_crops  # noqa: E402
from direg3d.handmodel import HandModel  # noqa: E402
from direg3d.synth.cli import SynthCommand, run  # noqa: E402
from direg3d.synth.dataset import SynthDataset  # noqa: E402
from direg3d.synth.raster import edge_bend_px  # noqa: E402
from direg3d.synth.render import Lighting, Skin, _unit_noise, render_view  # noqa: E402
from direg3d.synth.scene import RIG_MIRROR  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    rig = out / "rig.json"
    default_rig().save(rig)
    run(
        SynthCommand(
            out=out / "a",
            frames=24,
            seed=5,
            workers=1,
            frames_per_shard=12,
            rigs=(rig,),
            store_frames=True,
            detector_frames=True,
            preview=True,
        )
    )
    return out


def test_card_and_preview(dataset):
    card = json.loads((dataset / "a" / "card.json").read_text())
    assert card["frames"] == 24 and card["shards"] == 2
    assert card["crops"] > 10 and card["stereo_pairs"] > 0
    assert sum(card["wrist_depth_hist"]["counts"]) == card["hands"]
    assert (dataset / "a" / "preview.png").stat().st_size > 10_000


def test_stored_2d_keypoints_are_projections(dataset):
    d = SynthDataset(dataset / "a")
    for c in range(d.num_crops):
        f, k, h = d["crop_frame"][c], int(d["crop_camera"][c]), d["crop_hand"][c]
        cam = d.camera(f, k)
        kc = np.asarray(d["hand_keypoints_cam"][h, k], np.float64)
        left = d["crop_side"][c] == 1
        rot = np.asarray(d["frame_T_rig_cam"][f, k])[None, :3, :3]
        views = prepare_views(
            [cam], np.array([0]), d["crop_box"][c][None], np.array([left]), rig_rotations=rot
        )
        np.testing.assert_allclose(d["crop_meta"][c], views.metadata[0], rtol=1e-6, atol=1e-6)
        pix, _ = cam.project(kc)
        expect = pix @ views.affines[0, :, :2].T + views.affines[0, :, 2]
        np.testing.assert_allclose(d["crop_keypoints_2d"][c], expect, atol=1e-3)
        # ... which is the projection of the virtual-frame keypoints through the crop's own
        # camera (R_vc and K' of the metadata), as the projection loss computes it
        m = np.asarray(d["crop_meta"][c], np.float64)
        kp = m[15:24].reshape(3, 3)
        crop_cam = cam.with_intrinsics(kp[0, 0], kp[1, 1], kp[0, 2], kp[1, 2], 128, 128)
        kvirt = np.asarray(d["crop_keypoints_virtual"][c], np.float64)
        by_cam, _ = crop_cam.project(kvirt @ m[6:15].reshape(3, 3))
        np.testing.assert_allclose(d["crop_keypoints_2d"][c], by_cam, atol=1e-2)
        # and the virtual-frame keypoints are R_vc times the (mirrored) camera-frame ones
        kv = (mirror_points(kc) if left else kc) @ d["crop_rotation"][c].T
        np.testing.assert_allclose(d["crop_keypoints_virtual"][c], kv, atol=1e-5)


def test_stored_crop_and_meta_equal_geometry(dataset):
    d = SynthDataset(dataset / "a")
    for c in range(d.num_crops):
        f, k = d["crop_frame"][c], int(d["crop_camera"][c])
        cam = d.camera(f, k)
        frame = np.ascontiguousarray(d["frame_images"][f, k, : cam.height, : cam.width])
        left = np.array([d["crop_side"][c] == 1])
        rot = np.asarray(d["frame_T_rig_cam"][f, k])[None, :3, :3]
        views = prepare_views([cam], np.array([0]), d["crop_box"][c][None], left, rig_rotations=rot)
        crop = warp_crops([frame], np.array([0]), views.affines, np.zeros((1, 128, 128), np.uint8))
        np.testing.assert_array_equal(crop[0], d["crop_image"][c])
        np.testing.assert_allclose(views.metadata[0], d["crop_meta"][c], rtol=1e-12, atol=1e-12)


def test_visible_keypoints_on_silhouette(dataset):
    d = SynthDataset(dataset / "a")
    from direg3d.synth.dataset import SynthConfig, make_frame
    from direg3d.synth.render import hand_texture

    # re-render shard 0 (deterministic) and check visibility against its hand masks
    rig = default_rig()
    rng = np.random.default_rng([5, 0])
    model = HandModel.default()
    fr = make_frame(
        rng,
        model,
        SynthConfig(seed=5, rigs=(rig,)),
        hand_texture(model),
        np.random.default_rng([5, 0, 0, 1]),
    )
    assert fr.crops, "the first frame has detections"
    for c in fr.crops:
        rc = fr.scene.rig.cameras[c["camera"]]
        pix, _ = rc.camera.project(rc.rig_to_camera(fr.scene.hands[c["hand"]].keypoints))
        view = fr.views[c["camera"]]
        for kp in np.nonzero(c["visibility"])[0]:
            u, v = np.round(pix[kp]).astype(int)
            assert view.hand_id[v, u] == c["hand"]
    np.testing.assert_array_equal(fr.views[0].image, d["frame_images"][0, 0, :480, :640])


def test_box_centred_past_the_lens_is_a_missed_detection():
    """Seed 7, shard 17 of direg3d-synth stopped with "boxes[3]: centre lies outside the lens'
    valid angle": a jittered box of a hand at the image's rim. Such a box gives no crop."""
    from dataclasses import dataclass

    from direg3d.synth.dataset import SynthConfig, make_frame
    from direg3d.synth.scene import DetectorSimulation

    @dataclass(frozen=True)
    class RimDetector(DetectorSimulation):
        def detect(self, rng, mask):
            box = super().detect(rng, mask)
            if box is None or self.calls:
                return box
            self.calls.append(1)  # the first box moves far outside the image circle
            return box + np.array([-5000.0, -5000.0, -5000.0, -5000.0])

        calls: list = None

    model = HandModel.default()
    for seed in range(20):  # a frame with a hand seen in both views
        ref = make_frame(np.random.default_rng(seed), model, SynthConfig())
        if ref.pairs:
            break
    det = RimDetector(calls=[])
    fr = make_frame(np.random.default_rng(seed), model, SynthConfig(detector=det))
    assert det.calls == [1]
    first = (ref.crops[0]["camera"], ref.crops[0]["hand"])
    assert [(c["camera"], c["hand"]) for c in fr.crops] == [
        (c["camera"], c["hand"]) for c in ref.crops[1:]
    ], "only the bad box is dropped"
    assert first not in [(c["camera"], c["hand"]) for c in fr.crops]
    for a, b in zip(fr.crops, ref.crops[1:], strict=True):
        np.testing.assert_array_equal(a["image"], b["image"])  # the random stream is unchanged


def test_left_hand_render_is_mirror_of_mirrored_scene():
    model = HandModel.default()
    cam = default_rig()["left"].camera  # cx = 319.5: the mirror maps pixels onto pixels
    verts, _ = model.forward(
        np.array([0.3, 2.5, 0.2]), np.zeros(45), np.zeros(10), np.array([0.02, 0.05, 0.35])
    )
    left = verts @ RIG_MIRROR  # a left hand, here directly in camera coordinates
    bg = np.zeros((480, 640), np.float32)
    light = Lighting(read_noise=0.0, shot_noise=0.0, vignetting=0.0, light_dir=(0.0, 0.0, -1.0))
    skin = [Skin(variation=0.0)]
    zero = [np.zeros(model.num_vertices)]
    a = render_view(cam, [left], model.faces, skin, zero, light, bg, np.random.default_rng(0))
    b = render_view(
        cam, [mirror_points(left)], model.faces, skin, zero, light, bg, np.random.default_rng(0)
    )
    mirrored = mirror_image(b.image, cam.cx)
    diff = np.abs(a.image.astype(int) - mirrored.astype(int))
    assert (a.hand_id >= 0).sum() > 500
    assert np.mean(diff <= 2) > 0.995
    assert (
        np.mean((a.hand_id >= 0) == (mirror_image(b.hand_id.astype(np.uint8) + 1, cam.cx) > 0))
        > 0.998
    )


def test_unit_noise_is_the_stream_of_four_uniform_bytes():
    # the fast draw gives exactly the bytes (and leaves exactly the state) of the plain uint8
    # draw, also where the generator holds half of a 64-bit draw (after an odd uint32 count),
    # so data sets made before it are made again unchanged
    for shape in ((480, 640), (3, 5), (1, 1)):
        for held in (0, 1):
            a, b = np.random.default_rng(7), np.random.default_rng(7)
            a.integers(0, 2**32, held, dtype=np.uint32)
            b.integers(0, 2**32, held, dtype=np.uint32)
            ref = a.integers(0, 256, (4, *shape), dtype=np.uint8).sum(0, dtype=np.uint16)
            noise = _unit_noise(b, *shape)
            assert noise.dtype == np.float32 and noise.shape == shape
            assert np.array_equal(noise, ref.astype(np.float32) - 510.0)
            assert (
                a.integers(0, 2**32, 3, dtype=np.uint32).tolist()
                == b.integers(0, 2**32, 3, dtype=np.uint32).tolist()
            )
    big = _unit_noise(np.random.default_rng(1), 480, 640)
    assert abs(big.mean()) < 1.0 and abs(big.var() / (4 * (256**2 - 1) / 12) - 1) < 0.01


def test_deterministic_by_seed(tmp_path):
    for name in ("x", "y"):
        run(SynthCommand(out=tmp_path / name, frames=4, seed=9, workers=1, frames_per_shard=4))
    run(SynthCommand(out=tmp_path / "z", frames=4, seed=10, workers=1, frames_per_shard=4))
    x, y, z = (SynthDataset(tmp_path / n) for n in "xyz")
    for key in ("crop_image", "crop_meta", "hand_keypoints_rig", "pair_stereo"):
        np.testing.assert_array_equal(x[key], y[key])
    assert not np.array_equal(x["hand_keypoints_rig"][:1], z["hand_keypoints_rig"][:1])


def test_reader_round_trip_and_iterator(dataset):
    d = SynthDataset(dataset / "a")
    n = d.num_crops
    batches = list(d.iter_crops(batch_size=5))
    assert sum(b["crops"].shape[0] for b in batches) == n
    assert batches[0]["crops"].shape[1:] == (1, 128, 128) and batches[0]["meta"].dtype == np.float32
    # global indices: crop_hand points at the hand of the crop's frame
    assert (d["hand_frame"][d["crop_hand"]] == d["crop_frame"]).all()
    pairs = d["pair_crops"]
    assert (d["crop_hand"][pairs[:, 0]] == d["crop_hand"][pairs[:, 1]]).all()
    v = d.vertices_camera(0, 0)
    k = np.asarray(d["hand_keypoints_cam"][0, 0])
    assert np.linalg.norm(v.mean(0) - k.mean(0)) < 0.05
    with pytest.raises(ValueError, match="not a direg3d-synth data set"):
        SynthDataset(dataset)


def test_merge_reads_like_the_union(dataset, tmp_path):
    from direg3d.synth.cli import main as synth_main

    run(SynthCommand(out=tmp_path / "b", frames=6, seed=6, workers=1, frames_per_shard=6))
    a, b = SynthDataset(dataset / "a"), SynthDataset(tmp_path / "b")
    synth_main(
        [
            "--out",
            str(tmp_path / "m"),
            "--merge",
            str(dataset / "a"),
            "--merge",
            str(tmp_path / "b"),
        ]
    )
    m = SynthDataset(tmp_path / "m")
    assert m.num_crops == a.num_crops + b.num_crops
    assert m.card["frames"] == 30 and m.card["seed"] == [5, 6]
    # each part says how it was made, shard size included (the shard seeds depend on it)
    assert [p["frames_per_shard"] for p in m.card["merged_from"]] == [a.card["frames_per_shard"], 6]
    np.testing.assert_array_equal(m["crop_image"][a.num_crops :], b["crop_image"])
    # indices of the second data set are re-based past the first
    assert (m["hand_frame"][m["crop_hand"]] == m["crop_frame"]).all()
    pa = len(a["pair_crops"])
    np.testing.assert_array_equal(m["pair_crops"][pa:], b["pair_crops"] + a.num_crops)
    with pytest.raises(SystemExit, match="expected an empty or new folder"):
        synth_main(["--out", str(tmp_path / "m"), "--merge", str(tmp_path / "b")])
    with pytest.raises(SystemExit, match="has no card.json"):
        synth_main(["--out", str(tmp_path / "n"), "--merge", str(tmp_path)])
    with pytest.raises(SystemExit, match="has no card.json"):  # nothing linked before the check
        synth_main(["--out", str(tmp_path / "n"), "--merge", str(tmp_path / "b"), "--merge", "."])
    assert not (tmp_path / "n").exists()


def test_reader_opens_one_array_name_at_a_time(tmp_path):
    """A merged set of ~1000 shards failed with EMFILE: every memory map holds a descriptor."""
    import subprocess
    import sys

    pytest.importorskip("resource")
    if not Path("/proc/self/fd").is_dir():
        pytest.skip("needs /proc/self/fd to count open descriptors")
    run(SynthCommand(out=tmp_path / "d", frames=12, seed=8, workers=1, frames_per_shard=1))
    names = {f.stem for f in (tmp_path / "d").glob("shard_*/*.npy")}
    maps = 12 * len(names)
    expected = SynthDataset(tmp_path / "d").num_crops
    # in a child: allow the open descriptors plus 40 (12 shards' maps of one array fit, all
    # shards' maps of all arrays do not)
    code = f"""
import os, resource
from direg3d.synth.dataset import SynthDataset
n = len(os.listdir("/proc/self/fd"))
resource.setrlimit(resource.RLIMIT_NOFILE, (n + 40, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
d = SynthDataset({str(tmp_path / "d")!r})
assert d["crop_image"][::-1].shape[0] == d.num_crops  # lazy reads hold nothing open either
print(d.num_crops)
"""
    assert maps > 40 + 12, maps
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip()) == expected


def test_big_arrays_are_read_on_demand(dataset):
    from direg3d.synth.sharded import ShardedArray

    d = SynthDataset(dataset / "a")
    shards = sorted((dataset / "a").glob("shard_*"))
    # every lazy array this set has (patch_image: tests/test_verifier.py)
    assert set(SynthDataset.LAZY_ARRAYS) - set(d.arrays) == {"patch_image"}
    for name in set(SynthDataset.LAZY_ARRAYS) & set(d.arrays):
        assert isinstance(d[name], ShardedArray), name
        full = np.concatenate([np.load(s / f"{name}.npy") for s in shards])
        assert d[name].shape == full.shape
        rows = np.array([len(full) - 1, 0, len(full) // 2, 0])
        np.testing.assert_array_equal(d[name][rows], full[rows])
    assert isinstance(d["crop_meta"], np.ndarray) and not isinstance(d["crop_meta"], np.memmap)


def test_preload_reads_lazy_arrays_into_ram_unchanged(dataset):
    lazy, d = SynthDataset(dataset / "a"), SynthDataset(dataset / "a")
    n = d.preload()
    assert n == d["crop_image"].nbytes + d["hand_vertices_rig"].nbytes > 0
    for name in ("crop_image", "hand_vertices_rig"):
        assert type(d[name]) is np.ndarray, name
        np.testing.assert_array_equal(d[name], np.asarray(lazy[name]))
    assert d.preload() == 0  # already in RAM
    with pytest.raises(ValueError, match="crop_meta"):
        d.preload(("crop_meta",))


def test_reader_errors_name_the_file(dataset, tmp_path, monkeypatch):
    import errno
    import shutil

    import direg3d.synth.dataset as ds

    bad = tmp_path / "bad"
    shutil.copytree(dataset / "a", bad)
    (bad / "shard_00001" / "crop_meta.npy").write_bytes(b"not an npy file")
    with pytest.raises(ValueError, match=r"shard_00001/crop_meta.npy: corrupt shard array"):
        SynthDataset(bad)
    shutil.copy(dataset / "a" / "shard_00001" / "crop_meta.npy", bad / "shard_00001")
    (bad / "shard_00001" / "crop_image.npy").write_bytes(b"not an npy file")
    with pytest.raises(ValueError, match=r"shard_00001/crop_image.npy: corrupt shard array"):
        SynthDataset(bad)

    def emfile(*args, **kwargs):
        raise OSError(errno.EMFILE, "Too many open files")

    monkeypatch.setattr(ds.np, "load", emfile)
    with pytest.raises(ValueError, match=r"out of file descriptors .* raise the open-file limit"):
        SynthDataset(dataset / "a")


def test_fisheye_edges_are_straight_enough():
    model = HandModel.default()
    cam = default_rig()["left"].camera
    verts, _ = model.forward(np.zeros(3), np.zeros(45), np.zeros(10), np.array([-0.25, 0.1, 0.2]))
    # straight edges in the image: the fisheye bends them by well under a pixel (ARCHITECTURE.md)
    assert edge_bend_px(cam, verts, model.faces) < 0.6


def test_forearm_and_objects_occlude_but_are_not_hand_pixels():
    """A forearm (owned by its hand) and an object render, hide what is behind them, and never
    count as hand-mesh pixels (the detector's boxes stay the hand's)."""
    from direg3d.synth.props import Prop, PropOptions
    from direg3d.synth.render import hand_texture
    from direg3d.synth.scene import SceneHand, hand_axes, hand_props

    model = HandModel.default()
    cam = default_rig()["left"].camera
    params = {
        "global_orient": np.array([0.3, 2.5, 0.2]),
        "pose": np.zeros(45),
        "shape": np.zeros(10),
        "transl": np.array([0.02, 0.05, 0.35]),
    }
    verts, kps = model.forward(**params)
    hand = SceneHand("right", params, verts, kps)
    forearm = hand_props(np.random.default_rng(0), model, hand, 0, PropOptions(sleeve_p=0.0))
    assert len(forearm) == 1 and forearm[0].owner == 0 and forearm[0].skin
    # the forearm leaves the wrist away from the fingers
    axis = forearm[0].vertices.mean(0) - kps[0]
    assert axis @ hand_axes(model, params["global_orient"])[:, 0] < -0.05
    bg = np.zeros((480, 640), np.float32)
    light = Lighting(read_noise=0.0, shot_noise=0.0, vignetting=0.0)
    skin = [Skin(variation=0.0, crease_depth=0.3, nail_gain=0.3)]
    zero = [np.zeros(model.num_vertices)]
    tex = hand_texture(model)
    rng = np.random.default_rng(0)
    bare = render_view(cam, [verts], model.faces, skin, zero, light, bg, rng, (), tex)
    with_arm = render_view(cam, [verts], model.faces, skin, zero, light, bg, rng, forearm, tex)
    assert ((with_arm.owner == 0) & (with_arm.hand_id < 0)).sum() > 200  # forearm pixels
    assert (with_arm.hand_id == 0).sum() <= (bare.hand_id == 0).sum()
    # a plate between the camera and the hand hides it
    c = kps[9] * 0.5
    plate = Prop(
        np.array(
            [c + [-0.08, -0.08, 0], c + [0.08, -0.08, 0], c + [0.08, 0.08, 0], c + [-0.08, 0.08, 0]]
        ),
        np.array([[0, 1, 2], [0, 2, 3]]),
        np.full(4, 0.5),
        0.0,
    )
    hidden = render_view(cam, [verts], model.faces, skin, zero, light, bg, rng, (plate,), tex)
    assert (hidden.hand_id == 0).sum() < 0.2 * (bare.hand_id == 0).sum()
    # the plate's pixels belong to no hand, yet have a depth (they occlude keypoints)
    assert ((hidden.owner == -1) & np.isfinite(hidden.depth)).sum() > 500


def test_texture_darkens_creases_and_brightens_nails():
    from direg3d.synth.render import hand_texture

    model = HandModel.default()
    tex = hand_texture(model)
    assert np.isfinite(tex.joint).sum() > 0.5 * model.num_vertices  # fingers
    nails = (tex.nail > 0.4) & (tex.palmar < -0.6)
    assert 10 < nails.sum() < 0.1 * model.num_vertices
    assert tex.palm_length > 0.07


def test_detector_frames_are_the_runtimes_canvases_of_the_stored_frames(dataset):
    """--detector-frames stores each frame as the detector's canvas (the runtime's own
    function) and each hand's tight visible box per camera."""
    from direg3d.detector.frames import detector_view, quarter_turns

    d = SynthDataset(dataset / "a")
    canvas, affine = d["frame_detector"], d["frame_detector_affine"]
    assert canvas.shape[1:] == (2, 160, 160) and affine.shape[1:] == (2, 2, 3)
    for f in (0, 13):
        for k in range(2):
            c = d.camera(f, k)
            raw = np.asarray(d["frame_images"][f, k])[: c.height, : c.width]
            want, a = detector_view(raw, quarter_turns(d["frame_T_rig_cam"][f, k]))
            np.testing.assert_array_equal(np.asarray(canvas[f, k]), want)
            np.testing.assert_allclose(affine[f, k], a)
    box, px = d["hand_box_visible"], d["hand_visible_px"]
    seen = px > 0
    assert np.isfinite(box[seen]).all() and np.isnan(box[~seen]).all()
    w, h = box[seen][:, 2] - box[seen][:, 0], box[seen][:, 3] - box[seen][:, 1]
    assert (w * h >= px[seen] - 1e-9).all()  # the box holds every visible pixel


def test_baseline_range_is_drawn_recorded_and_reproduced(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "model_card", Path(__file__).resolve().parents[1] / "tools" / "model_card.py"
    )
    model_card = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(model_card)
    synth_commands = model_card.synth_commands

    run(
        SynthCommand(
            out=tmp_path / "w",
            frames=8,
            seed=3,
            workers=1,
            frames_per_shard=8,
            baseline_mm=(45, 50),
        )
    )
    d = SynthDataset(tmp_path / "w")
    t = np.asarray(d["frame_T_rig_cam"])[:, :, :3, 3]
    baseline = np.linalg.norm(t[:, 1] - t[:, 0], axis=-1)
    assert ((baseline > 0.045 - 1e-9) & (baseline < 0.050 + 1e-9)).all(), baseline
    assert d.card["baseline_mm"] == [45.0, 50.0]
    assert synth_commands(d.card, "w")[0].endswith("--frames-per-shard 8 --baseline-mm 45,50")
    run(SynthCommand(out=tmp_path / "v", frames=2, seed=3, workers=1, frames_per_shard=2))
    assert "--baseline-mm" not in synth_commands(SynthDataset(tmp_path / "v").card, "v")[0]
    with pytest.raises(ValueError, match="baseline_mm: expected LOW,HIGH"):
        SynthCommand(out=tmp_path / "x", baseline_mm=(120, 60))
