"""Dataset shards: generation of frames into records, and the NumPy reader.

A data set is a folder with ``card.json`` and ``shard_XXXXX/`` folders, each holding ``.npy``
arrays (memory-mappable with ``np.load(..., mmap_mode="r")``). Shard s is generated from
``np.random.default_rng([seed, s])`` alone, so shards can be made by any process or machine.

Arrays of a shard (F frames, H hands, C crops, P stereo pairs, K cameras, V vertices):

==========================  ================  ===============================================
frame_cameras               (F, K, 10) f64    fx, fy, cx, cy, k1..k4, width, height
frame_T_rig_cam             (F, K, 4, 4) f64  camera -> rig
frame_images (optional)     (F, K, Hm, Wm) u8 raw frames (``store_frames``), zero-padded
frame_detector (optional)   (F, K, S, S)      the detector's upright canvas of each frame
                            u8                (``store_detector_frames``, ``detector/frames.py``)
frame_detector_affine (opt) (F, K, 2, 3) f64  raw pixels -> canvas pixels
patch_* (optional)          (M, ...)          the verifier's patches (``verifier_patches``,
                                              ``detector/patch_data.py``), ``patch_frame``
                                              global like ``crop_frame``
hand_frame                  (H,) i32
hand_side                   (H,) i8           0 right, 1 left
hand_global_orient          (H, 3) f32        right-hand model parameters, rig frame (for a
hand_pose, hand_shape       (H, 45), (H, 10)  left hand: of the right hand it mirrors)
hand_transl                 (H, 3) f32
hand_keypoints_rig          (H, 21, 3) f32    metres
hand_vertices_rig           (H, V, 3) f32     metres (camera frame: ``vertices_camera``)
hand_keypoints_cam          (H, K, 21, 3) f32 metres, each camera's frame
hand_visible_px             (H, K) i32        visible pixels of the hand in each view
hand_box_visible            (H, K, 4) f64     tight box of those pixels, x0, y0, x1, y1 raw px
                                              (pixel centres at integers; NaN: none visible)
crop_frame, crop_hand       (C,) i32
crop_camera, crop_side      (C,) i8
crop_box                    (C, 4) f64        square detector box, raw (unmirrored) image px
crop_image                  (C, 128, 128) u8  the network's crop (mirrored for left hands)
crop_meta                   (C, 28) f64       raw metadata of the (mirrored) box
crop_rotation               (C, 3, 3) f64     R_vc, (mirrored) camera -> virtual camera
crop_keypoints_2d           (C, 21, 2) f32    crop pixels, of the network's crop
crop_keypoints_virtual      (C, 21, 3) f32    the crop's virtual camera frame (mirrored)
crop_visibility             (C, 21) bool      keypoint not occluded in this view
pair_crops                  (P, 2) i32        crops of one hand in cameras 0 and 1
pair_stereo                 (P, 12) f64       R_ab row-major, t_ab (mirrored space for left)
==========================  ================  ===============================================
"""

from __future__ import annotations

import errno
import json
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from direg3d.detector.frames import DETECTOR_SIZE, detector_view, quarter_turns
from direg3d.geometry import Rig, default_rig, mirror_points
from direg3d.geometry.mirror import mirror_transform
from direg3d.geometry.stereo import stereo_extrinsics, stereo_vectors
from direg3d.geometry.views import prepare_views, warp_crops
from direg3d.handmodel import HandModel
from direg3d.synth.background import sample_background
from direg3d.synth.render import (
    HandTexture,
    Lighting,
    RenderedView,
    Skin,
    hand_texture,
    render_view,
)
from direg3d.synth.scene import (
    DetectorSimulation,
    RigDistribution,
    Scene,
    SceneOptions,
    sample_scene,
)
from direg3d.synth.sharded import ShardedArray

GENERATOR_VERSION = "direg3d-synth-3"
#: A keypoint is visible where the rendered surface is at most this much nearer than the
#: keypoint itself (joint centres lie up to ~1 cm under the skin).
VISIBILITY_TOLERANCE_M = 0.015


@dataclass(frozen=True)
class SynthConfig:
    """What to generate (one config for ``direg3d-synth``)."""

    frames_per_shard: int = 200
    seed: int = 0
    store_frames: bool = False
    store_detector_frames: bool = False
    detector_size: int = DETECTOR_SIZE  # the detector canvases' side in pixels
    #: also the verifier's patches (``detector/patch_data.py``), about the candidates of the
    #: detector ONNX file ``proposal_model`` (None: the shipped one) among others
    verifier_patches: bool = False
    proposal_model: str | None = None
    rig_distribution: RigDistribution = field(default_factory=RigDistribution)
    detector: DetectorSimulation = field(default_factory=DetectorSimulation)
    scene: SceneOptions = field(default_factory=SceneOptions)
    rigs: tuple[Rig, ...] = ()  # fixed rigs (from files) instead of the distribution
    #: the rig that ``rig_distribution`` varies (made once: a camera builds its lens tables)
    base_rig: Rig = field(default_factory=default_rig)


@dataclass(eq=False)
class FrameRecord:
    scene: Scene
    views: list[RenderedView]
    crops: list[dict]
    pairs: list[tuple[int, int, np.ndarray]]
    patches: dict | None = None


def render_scene(
    scene: Scene,
    model: HandModel,
    rng: np.random.Generator,
    lighting: Lighting | None = None,
    skins: list[Skin] | None = None,
    background: np.ndarray | None = None,
    albedo_noise: list[np.ndarray] | None = None,
    texture: HandTexture | None = None,
) -> list[RenderedView]:
    """Both views of a scene (same lights, a shared background texture shifted per view).

    ``lighting``, ``skins``, ``albedo_noise`` and ``background`` (float32, at least
    (H + 16, W + 64) of the first camera) are sampled when not given (in that order, which fixes
    the data set's random stream); a sequence passes them to keep them fixed over time.
    """
    texture = texture or hand_texture(model)
    lighting = lighting or Lighting.sample(rng)
    skins = skins or [Skin.sample(rng) for _ in scene.hands]
    noise = albedo_noise or [s.variation * rng.standard_normal(model.num_vertices) for s in skins]
    cam0 = scene.rig.cameras[0].camera
    bg = background
    if bg is None:
        bg, _ = sample_background(rng, cam0.width + 64, cam0.height + 16)
    views = []
    for i, rc in enumerate(scene.rig):
        cam = rc.camera
        x = 0 if i == 0 else 64
        if bg.shape[0] >= cam.height + 16 and bg.shape[1] >= cam.width + x:
            view_bg = bg[8 : 8 + cam.height, x : x + cam.width]
        else:
            view_bg, _ = sample_background(rng, cam.width, cam.height)
        hands_cam = [rc.rig_to_camera(h.vertices) for h in scene.hands]
        props = [replace(p, vertices=rc.rig_to_camera(p.vertices)) for p in scene.props]
        views.append(
            render_view(
                cam, hands_cam, model.faces, skins, noise, lighting, view_bg, rng, props, texture
            )
        )
    return views


def keypoint_visibility(camera, view: RenderedView, hand: int, kps_cam: np.ndarray) -> np.ndarray:
    """(21,) bool: keypoint projects onto this hand's rendered pixels (its mesh or its forearm)
    at about its depth."""
    pix, valid = camera.project(kps_cam)
    u = np.round(pix[:, 0]).astype(int)
    v = np.round(pix[:, 1]).astype(int)
    inside = valid & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    out = np.zeros(kps_cam.shape[0], bool)
    ui, vi = u[inside], v[inside]
    dist = np.linalg.norm(kps_cam[inside], axis=1)
    out[inside] = (view.owner[vi, ui] == hand) & (
        view.depth[vi, ui] >= dist - VISIBILITY_TOLERANCE_M
    )
    return out


def make_frame(
    rng: np.random.Generator,
    model: HandModel,
    config: SynthConfig,
    texture: HandTexture | None = None,
    scene_rng: np.random.Generator | None = None,
) -> FrameRecord:
    """Sample, render and crop one frame (``texture``: ``hand_texture(model)``, made once).

    ``scene_rng`` draws the scene (rig, hands, props) apart from the rendering's ``rng``, so
    that the same seeds give the same hands through any fixed rig, whatever its resolution.
    """
    srng = rng if scene_rng is None else scene_rng
    rig = config.rigs[srng.integers(len(config.rigs))] if config.rigs else None
    scene = sample_scene(srng, model, rig, config.rig_distribution, config.scene, config.base_rig)
    views = render_scene(scene, model, rng, texture=texture)
    cams = [rc.camera for rc in scene.rig]
    crops: list[dict] = []
    det_boxes, det_cam, det_hand = [], [], []
    for k, view in enumerate(views):
        for h in range(len(scene.hands)):
            box = config.detector.detect(rng, view.hand_id == h)
            # a jittered box of a hand at the image's rim can centre past the lens' valid
            # angle, where no virtual camera exists: the runtime skips such a box, so the
            # data set has no crop for it (a missed detection; the random stream is unchanged)
            if box is None or not cams[k].in_lens(0.5 * (box[:2] + box[2:])):
                continue
            det_boxes.append(box)
            det_cam.append(k)
            det_hand.append(h)
    pairs: list[tuple[int, int, np.ndarray]] = []
    if det_boxes:
        boxes = np.array(det_boxes)
        idx = np.array(det_cam)
        mirror = np.array([scene.hands[h].side == "left" for h in det_hand])
        v = prepare_views(cams, idx, boxes, mirror, rig_rotations=scene.rig.rotations)
        images = warp_crops(
            [vw.image for vw in views], idx, v.affines, np.empty((len(boxes), 128, 128), np.uint8)
        )
        for i, (k, h) in enumerate(zip(det_cam, det_hand, strict=True)):
            rc, hand = scene.rig.cameras[k], scene.hands[h]
            kps_cam = rc.rig_to_camera(hand.keypoints)
            vis = keypoint_visibility(rc.camera, views[k], h, kps_cam)
            kps_net = mirror_points(kps_cam) if mirror[i] else kps_cam
            pix, _ = rc.camera.project(kps_cam)
            affine = v.affines[i]  # raw pixels -> crop pixels, mirror and roll included
            crops.append(
                {
                    "camera": k,
                    "hand": h,
                    "side": int(mirror[i]),
                    "box": boxes[i],
                    "image": images[i],
                    "meta": v.metadata[i],
                    "rotation": v.rotations[i],
                    "keypoints_2d": pix @ affine[:, :2].T + affine[:, 2],
                    "keypoints_virtual": kps_net @ v.rotations[i].T,
                    "visibility": vis,
                }
            )
        # stereo pairs: the same hand detected in cameras 0 and 1
        for h in range(len(scene.hands)):
            ia = [i for i, c in enumerate(crops) if c["hand"] == h and c["camera"] == 0]
            ib = [i for i, c in enumerate(crops) if c["hand"] == h and c["camera"] == 1]
            if ia and ib and len(scene.rig) >= 2:
                a, b = ia[0], ib[0]
                left = crops[a]["side"] == 1
                ta, tb = scene.rig.cameras[0].T_rig_cam, scene.rig.cameras[1].T_rig_cam
                if left:  # mirrored space: the cameras' rotations conjugated by the mirror
                    ta, tb = mirror_transform(ta), mirror_transform(tb)
                r_ab, t_ab = stereo_extrinsics(
                    crops[a]["rotation"][None], ta, crops[b]["rotation"][None], tb
                )
                pairs.append((a, b, stereo_vectors(r_ab, t_ab)[0]))
    return FrameRecord(scene, views, crops, pairs)


def generate_shard(
    out_dir: Path, shard: int, config: SynthConfig, model: HandModel | None = None
) -> dict:
    """Generate shard ``shard`` into ``out_dir/shard_XXXXX`` and return its counts."""
    model = model or HandModel.default()
    rng = np.random.default_rng([config.seed, shard])
    texture = hand_texture(model)
    proposals = None
    if config.verifier_patches:
        from direg3d.assets import shipped_detector
        from direg3d.detector.patch_data import ProposalModel, frame_patches

        proposals = ProposalModel.load(config.proposal_model or shipped_detector())
    frames = []
    for i in range(config.frames_per_shard):
        fr = make_frame(
            rng, model, config, texture, np.random.default_rng([config.seed, shard, i, 1])
        )
        if proposals is not None:
            fr.patches = frame_patches(
                np.random.default_rng([config.seed, shard, i, 2]),
                fr.views,
                fr.scene.rig,
                [h.side for h in fr.scene.hands],
                proposals,
            )
        frames.append(fr)
    arrays = _to_arrays(frames, config, model)
    path = Path(out_dir) / f"shard_{shard:05d}"
    path.mkdir(parents=True, exist_ok=True)
    for name, arr in arrays.items():
        np.save(path / f"{name}.npy", arr)
    stats = _shard_stats(arrays)
    (path / "shard.json").write_text(json.dumps(stats))
    return stats


def _to_arrays(frames: list[FrameRecord], config: SynthConfig, model: HandModel) -> dict:
    n_k = max(len(f.scene.rig) for f in frames)
    out: dict[str, list] = {k: [] for k in _ARRAY_NAMES}
    hand_offset = 0
    crop_offset = 0
    for fi, fr in enumerate(frames):
        cams = np.zeros((n_k, 10))
        trc = np.tile(np.eye(4), (n_k, 1, 1))
        for k, rc in enumerate(fr.scene.rig):
            c = rc.camera
            cams[k] = [c.fx, c.fy, c.cx, c.cy, *c.k, c.width, c.height]
            trc[k] = rc.T_rig_cam
        out["frame_cameras"].append(cams)
        out["frame_T_rig_cam"].append(trc)
        for h, hand in enumerate(fr.scene.hands):
            out["hand_frame"].append(fi)
            out["hand_side"].append(int(hand.side == "left"))
            for key in ("global_orient", "pose", "shape", "transl"):
                out[f"hand_{key}"].append(hand.params[key])
            out["hand_keypoints_rig"].append(hand.keypoints)
            out["hand_vertices_rig"].append(hand.vertices)
            kc = np.zeros((n_k, 21, 3))
            px = np.zeros(n_k, np.int32)
            box = np.full((n_k, 4), np.nan)
            for k, rc in enumerate(fr.scene.rig):
                kc[k] = rc.rig_to_camera(hand.keypoints)
                mask = fr.views[k].hand_id == h
                px[k] = int(mask.sum())
                if px[k]:
                    cols = np.flatnonzero(mask.any(axis=0))
                    rows = np.flatnonzero(mask.any(axis=1))
                    box[k] = (cols[0] - 0.5, rows[0] - 0.5, cols[-1] + 0.5, rows[-1] + 0.5)
            out["hand_keypoints_cam"].append(kc)
            out["hand_visible_px"].append(px)
            out["hand_box_visible"].append(box)
        for c in fr.crops:
            out["crop_frame"].append(fi)
            out["crop_hand"].append(hand_offset + c["hand"])
            out["crop_camera"].append(c["camera"])
            out["crop_side"].append(c["side"])
            for key in ("box", "image", "meta", "rotation", "keypoints_2d", "keypoints_virtual"):
                out[f"crop_{key}"].append(c[key])
            out["crop_visibility"].append(c["visibility"])
        for a, b, vec in fr.pairs:
            out["pair_crops"].append((crop_offset + a, crop_offset + b))
            out["pair_stereo"].append(vec)
        hand_offset += len(fr.scene.hands)
        crop_offset += len(fr.crops)
    arrays = {}
    for name, (dtype, tail) in _ARRAY_NAMES.items():
        vals = out[name]
        if name == "hand_vertices_rig":
            tail = (model.num_vertices, 3)
        if not vals:  # a shard without hands or crops: (0, ...) arrays, reshaped below
            tail = tuple(max(t, 0) for t in tail)
        arrays[name] = np.asarray(vals, dtype=dtype).reshape((len(vals), *tail))
    arrays["frame_cameras"] = arrays["frame_cameras"].reshape(len(frames), n_k, 10)
    arrays["frame_T_rig_cam"] = arrays["frame_T_rig_cam"].reshape(len(frames), n_k, 4, 4)
    arrays["hand_keypoints_cam"] = arrays["hand_keypoints_cam"].reshape(-1, n_k, 21, 3)
    arrays["hand_visible_px"] = arrays["hand_visible_px"].reshape(-1, n_k)
    arrays["hand_box_visible"] = arrays["hand_box_visible"].reshape(-1, n_k, 4)
    if config.store_frames:
        hm = max(int(fr.views[k].image.shape[0]) for fr in frames for k in range(len(fr.views)))
        wm = max(int(fr.views[k].image.shape[1]) for fr in frames for k in range(len(fr.views)))
        imgs = np.zeros((len(frames), n_k, hm, wm), np.uint8)
        for fi, fr in enumerate(frames):
            for k, vw in enumerate(fr.views):
                imgs[fi, k, : vw.image.shape[0], : vw.image.shape[1]] = vw.image
        arrays["frame_images"] = imgs
    if config.store_detector_frames:
        size = config.detector_size
        canvas = np.zeros((len(frames), n_k, size, size), np.uint8)
        affine = np.zeros((len(frames), n_k, 2, 3))
        for fi, fr in enumerate(frames):
            for k, (vw, rc) in enumerate(zip(fr.views, fr.scene.rig, strict=True)):
                turns = quarter_turns(rc.T_rig_cam)
                _, affine[fi, k] = detector_view(vw.image, turns, size, canvas[fi, k])
        arrays["frame_detector"] = canvas
        arrays["frame_detector_affine"] = affine
    if config.verifier_patches:
        from direg3d.detector.patch_data import PATCH_ARRAYS

        for name, (dtype, tail) in PATCH_ARRAYS.items():
            parts = [fr.patches[name] for fr in frames]
            if name == "patch_frame":
                parts = [p + fi for fi, p in enumerate(parts)]
            arrays[name] = np.concatenate(parts).astype(dtype).reshape((-1, *tail))
    return arrays


_ARRAY_NAMES: dict[str, tuple[type, tuple[int, ...]]] = {
    "frame_cameras": (np.float64, (-1,)),
    "frame_T_rig_cam": (np.float64, (-1,)),
    "hand_frame": (np.int32, ()),
    "hand_side": (np.int8, ()),
    "hand_global_orient": (np.float32, (3,)),
    "hand_pose": (np.float32, (45,)),
    "hand_shape": (np.float32, (10,)),
    "hand_transl": (np.float32, (3,)),
    "hand_keypoints_rig": (np.float32, (21, 3)),
    "hand_vertices_rig": (np.float32, (-1, 3)),
    "hand_keypoints_cam": (np.float32, (-1,)),
    "hand_visible_px": (np.int32, (-1,)),
    "hand_box_visible": (np.float64, (-1,)),
    "crop_frame": (np.int32, ()),
    "crop_hand": (np.int32, ()),
    "crop_camera": (np.int8, ()),
    "crop_side": (np.int8, ()),
    "crop_box": (np.float64, (4,)),
    "crop_image": (np.uint8, (128, 128)),
    "crop_meta": (np.float64, (28,)),
    "crop_rotation": (np.float64, (3, 3)),
    "crop_keypoints_2d": (np.float32, (21, 2)),
    "crop_keypoints_virtual": (np.float32, (21, 3)),
    "crop_visibility": (bool, (21,)),
    "pair_crops": (np.int32, (2,)),
    "pair_stereo": (np.float64, (12,)),
}


def _shard_stats(arrays: dict) -> dict:
    depth = arrays["hand_keypoints_rig"][:, 0, 2] if len(arrays["hand_keypoints_rig"]) else []
    vis = arrays["crop_visibility"].mean(1) if len(arrays["crop_visibility"]) else []
    return {
        "frames": int(arrays["frame_cameras"].shape[0]),
        "hands": int(arrays["hand_frame"].shape[0]),
        "left_hands": int((arrays["hand_side"] == 1).sum()),
        "crops": int(arrays["crop_frame"].shape[0]),
        "stereo_pairs": int(arrays["pair_crops"].shape[0]),
        "patches": int(arrays["patch_frame"].shape[0]) if "patch_frame" in arrays else 0,
        "wrist_depth_hist": np.histogram(depth, bins=10, range=(0.1, 0.8))[0].tolist(),
        "visible_share_hist": np.histogram(vis, bins=10, range=(0, 1))[0].tolist(),
    }


# --------------------------------------------------------------------------- reading
class SynthDataset:
    """Read-only view of a generated data set, all shards concatenated.

    The small per-row arrays (labels, metadata, indices: about 3 kB a frame) are read into
    memory; the big ones (``LAZY_ARRAYS``: crop images, hand meshes, raw frames) are
    :class:`~direg3d.synth.sharded.ShardedArray` views that read the rows asked for, so a set
    of any size opens in seconds and costs RAM only for what the page cache keeps. Index them
    before converting (``data["crop_image"][idx]``): ``np.asarray`` of a lazy array reads all
    of it.
    """

    #: arrays read on demand (row-indexable, not NumPy arrays)
    LAZY_ARRAYS = (
        "crop_image",
        "hand_vertices_rig",
        "frame_images",
        "frame_detector",
        "patch_image",
    )

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        card = self.root / "card.json"
        shards = sorted(self.root.glob("shard_*"))
        if not shards:
            raise ValueError(f"{self.root}: no shard_* folders: not a direg3d-synth data set")
        self.card = json.loads(card.read_text()) if card.is_file() else {}
        files: dict[str, list[Path]] = {}
        for shard in shards:
            for f in sorted(shard.glob("*.npy")):
                files.setdefault(f.stem, []).append(f)
        # make per-shard indices global
        self._shard_sizes = []
        for shard in shards:
            try:
                self._shard_sizes.append(json.loads((shard / "shard.json").read_text()))
            except (OSError, ValueError) as exc:
                raise ValueError(
                    f"{shard}: no readable shard.json ({type(exc).__name__}): an incomplete or "
                    "foreign data set"
                ) from None
        offsets = {
            key: np.cumsum([0] + [s[key] for s in self._shard_sizes])[:-1]
            for key in ("frames", "hands", "crops")
        }
        index_of = {
            "crop_frame": "frames",
            "hand_frame": "frames",
            "crop_hand": "hands",
            "pair_crops": "crops",
            "patch_frame": "frames",
        }
        self.arrays: dict[str, np.ndarray | ShardedArray] = {}
        for name, paths in files.items():
            if name in self.LAZY_ARRAYS:
                self.arrays[name] = ShardedArray(paths)
                continue
            # one array name at a time: a memory map holds a file descriptor until the chunks
            # are concatenated, and ~1000 shards x 23 arrays would pass the usual limits
            chunks = []
            for f in paths:
                try:
                    chunks.append(np.load(f, mmap_mode="r"))
                except (OSError, ValueError) as exc:
                    # ValueErrors both, so that the CLIs print them as one line
                    if getattr(exc, "errno", None) in (errno.EMFILE, errno.ENFILE):
                        raise ValueError(
                            f"{f}: out of file descriptors while memory-mapping {len(paths)} "
                            f"shards of {name}.npy: raise the open-file limit (ulimit -n)"
                        ) from None
                    raise ValueError(f"{f}: corrupt shard array: {exc}") from None
            if name in index_of:
                if len(chunks) != len(shards):
                    raise ValueError(
                        f"{self.root}: {name}.npy in {len(chunks)} of {len(shards)} shards"
                    )
                offs = offsets[index_of[name]]
                chunks = [np.asarray(c) + o for c, o in zip(chunks, offs, strict=True)]
            self.arrays[name] = np.concatenate(chunks)  # a copy in RAM: the maps close

    def __getitem__(self, name: str) -> np.ndarray | ShardedArray:
        return self.arrays[name]

    def preload(self, names: tuple[str, ...] = ("crop_image", "hand_vertices_rig")) -> int:
        """Read lazy arrays into RAM once (training reads random rows of them at every step,
        and where the page cache is reclaimed those reads go to disk). Returns the bytes read.

        Raises
        ------
        ValueError
            When a name is not one of :attr:`LAZY_ARRAYS`.
        """
        total = 0
        for name in names:
            if name not in self.LAZY_ARRAYS:
                raise ValueError(f"names: expected some of {self.LAZY_ARRAYS}, got {name!r}")
            arr = self.arrays.get(name)
            if isinstance(arr, ShardedArray):
                self.arrays[name] = np.asarray(arr)
                total += self.arrays[name].nbytes
        return total

    @property
    def num_crops(self) -> int:
        return int(self.arrays["crop_frame"].shape[0])

    def camera(self, frame: int, k: int):
        """The FisheyeCamera of view k of a frame."""
        from direg3d.geometry import FisheyeCamera

        c = self.arrays["frame_cameras"][frame, k]
        return FisheyeCamera(c[0], c[1], c[2], c[3], tuple(c[4:8]), int(c[8]), int(c[9]))

    def vertices_camera(self, hand: int, k: int) -> np.ndarray:
        """Hand vertices (V, 3) in camera k's frame, metres."""
        t = self.arrays["frame_T_rig_cam"][self.arrays["hand_frame"][hand], k]
        return (np.asarray(self.arrays["hand_vertices_rig"][hand]) - t[:3, 3]) @ t[:3, :3]

    def iter_crops(self, batch_size: int = 32) -> Iterator[dict[str, np.ndarray]]:
        """Batches of ``crops`` (B, 1, 128, 128) uint8 and raw ``meta`` (B, 28) float32 (the
        NumPy iterator that calibration readers use)."""
        n = self.num_crops
        for s in range(0, n, batch_size):
            yield {
                "crops": np.asarray(self.arrays["crop_image"][s : s + batch_size])[:, None],
                "meta": np.asarray(self.arrays["crop_meta"][s : s + batch_size], np.float32),
            }
