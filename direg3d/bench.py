"""``direg3d-bench --crops 4 [--detector [PATH]] [--model int8|fp32|PATH ...] [--threads N]
[--frames N] [--scene rendered|noise] [--rig FILE] [--pace-ms MS] [--json F]``.

End-to-end ``HandTracker.track`` latency, per stage p50/p90/p99/max, the share of frames within
the budget, fp32 and int8 (and torch eager where torch is installed) side by side in one run,
RSS and model size, and a latency histogram PNG. ``--soak N`` instead runs N frames and reports
memory and p99 over time.

The frames (``--scene``): ``rendered`` (default) is a rendered two-hand sequence through the
default rig or ``--rig FILE`` (your headset's: its cameras' resolution sets the detector's and
the verifier's cost; ``synth/sequence.py``, ``--scene-frames`` frames played back and forth),
what a user's camera gives: without ``--detector`` the tracker gets the hands' true boxes
(at most ``--crops`` a frame: right hand in both cameras, then left), with ``--detector`` it gets
the frames alone and its built-in detector runs on every frame, with its verifier and side check
on the candidates the frames really give (its own stage, ``stages_ms.detector``). ``noise`` is
the older worst-case input: noise frames and ``--crops`` fixed boxes, where the detector finds
nothing, so its verifier's worst case (four candidates in each camera) is timed on every frame
and added to the detector stage and the end-to-end figure. Either way, the verifier's and the
side check's worst cases (``stages_ms.verifier_worst_case``, with the most boxes the cameras
propose to each other; two new candidates in each camera, each run both ways:
``stages_ms.side_check_worst_case``) are timed beside every frame, and
``end_to_end_new_hands_ms`` is the end-to-end figure with the side check's worst case added.
``crops_per_frame`` counts the crops the tracker ran.

``--pace-ms`` starts frames that far apart, as a camera would (0: back to back): on a machine
whose idle cores slow down or lose their caches between frames, this is the latency an app sees.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from direg3d.configfile import from_namespace
from direg3d.detector.decode import Candidates
from direg3d.detector.frames import quarter_turns
from direg3d.geometry import Rig, default_rig
from direg3d.machine import cpu_description
from direg3d.runtime.budget import BudgetSettings
from direg3d.runtime.detector import DetectorOptions
from direg3d.runtime.results import Detection
from direg3d.runtime.tracker import HandTracker, HandTrackerOptions


@dataclass(frozen=True)
class BenchConfig:
    crops: int = 4
    # () = the shipped int8 build and fp32 beside it where fp32 is installed (the runtime-only
    # wheel carries the int8 builds alone)
    models: tuple[str, ...] = ()
    threads: int = 2
    frames: int = 500
    warmup: int = 30
    json: Path | None = None
    png: Path | None = None  # the latency histogram, written only where asked
    budget_ms: float = 9.0
    soak: int = 0
    torch_eager: bool = True
    detector: bool = False
    detector_model: Path | None = None  # default: the shipped int8 detector
    scene: str = "rendered"  # "rendered": a rendered two-hand sequence; "noise": noise frames
    scene_frames: int = 90  # frames of the rendered sequence (played back and forth)
    scene_seed: int = 2  # a sequence whose two hands both cameras see on every frame
    pace_ms: float = 0.0  # a frame's start this long after the last one's (0: back to back)
    rig: Path | None = None  # the rendered scene's rig (JSON or Kalibr camchain; default rig)

    def __post_init__(self) -> None:
        if self.scene not in ("rendered", "noise"):
            raise ValueError(f"scene: expected 'rendered' or 'noise', got {self.scene!r}")
        if self.rig is not None and self.scene == "noise":
            raise ValueError(
                "rig: a rig is for the rendered scene (the noise scene's boxes are the default "
                "rig's)"
            )
        if self.scene_frames < 2:
            raise ValueError(f"scene_frames: expected >= 2, got {self.scene_frames}")
        if not self.pace_ms >= 0:
            raise ValueError(f"pace_ms: expected >= 0 ms, got {self.pace_ms}")
        if self.frames < 1:
            raise ValueError(f"frames: expected >= 1, got {self.frames}")
        if self.soak < 0:
            raise ValueError(f"soak: expected >= 0 frames, got {self.soak}")
        if self.warmup < 0:
            raise ValueError(f"warmup: expected >= 0, got {self.warmup}")
        if self.threads < 1:
            raise ValueError(f"threads: expected >= 1, got {self.threads}")
        if not self.budget_ms > 0:
            raise ValueError(f"budget_ms: expected > 0, got {self.budget_ms}")


def _models(cfg: BenchConfig) -> tuple[str, ...]:
    from direg3d.assets import DEFAULT_FP32

    if cfg.models:
        return cfg.models
    return ("int8", "fp32") if DEFAULT_FP32.is_file() else ("int8",)


def _resolve(model: str) -> Path:
    """``int8``: the shipped int8 build the tracker picks for this CPU; ``int8_reduce_range`` /
    ``int8_vnni``: one build by name; ``fp32``; anything else: a path."""
    from direg3d.assets import DEFAULT_FP32, DEFAULT_INT8, DEFAULT_INT8_VNNI, shipped_int8_model

    if model == "int8":  # reads the CPU's flags, so only when asked
        return shipped_int8_model()
    named = {
        "int8_reduce_range": DEFAULT_INT8,
        "int8_vnni": DEFAULT_INT8_VNNI,
        "fp32": DEFAULT_FP32,
    }
    return named.get(model, Path(model))


def _rss_mb() -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@dataclass(frozen=True)
class _Scene:
    """The bench's input: a rig, frames by camera name per frame, the detections passed with
    each frame (None: the frames alone), and whether it is the noise input."""

    rig: Rig
    frames: list[dict[str, np.ndarray]]
    detections: list[list[Detection] | None]
    noise: bool


def _scene(cfg: BenchConfig) -> _Scene:
    """The frames :func:`bench_model` tracks (module docstring)."""
    if cfg.scene == "noise":
        rig, frames, dets = _inputs(cfg.crops)
        return _Scene(rig, [frames], [dets], True)
    try:
        from direg3d.handmodel import HandModel
        from direg3d.synth.scene import DetectorSimulation
        from direg3d.synth.sequence import render_sequence
    except ImportError as exc:  # the runtime-only install has no renderer
        raise ValueError(
            f"scene: 'rendered' needs the renderer (pip install 'direg3d[synth]': {exc}); "
            "--scene noise needs only the runtime"
        ) from None

    rig = default_rig() if cfg.rig is None else Rig.read(cfg.rig)
    model = HandModel.default()
    rng = np.random.default_rng(cfg.scene_seed)
    n = min(cfg.scene_frames, cfg.warmup + max(cfg.frames, cfg.soak))
    truth = DetectorSimulation(miss_p=0.0, truncate_p=0.0)
    frames, dets = [], []
    for hands, views in render_sequence(rig, model, rng, cfg.scene_seed, max(n, 2)):
        frames.append({rc.name: v.image for rc, v in zip(rig, views, strict=True)})
        boxes = [
            Detection(rc.name, hand.side, tuple(map(float, box)), 0.9)
            for h, hand in enumerate(hands)
            for rc, view in zip(rig, views, strict=True)
            if (box := truth.detect(rng, view.hand_id == h)) is not None
        ]
        dets.append(None if cfg.detector else boxes[: cfg.crops])
    return _Scene(rig, frames, dets, False)


def _inputs(crops: int, seed: int = 0):
    """Noise frames and ``crops`` detections of plausible hands (boxes around the image
    centre)."""
    rig = default_rig()
    rng = np.random.default_rng(seed)
    frames = {n: rng.integers(0, 255, (480, 640), dtype=np.uint8) for n in rig.names}
    boxes = {
        ("left", "right"): (300.0, 230.0, 420.0, 350.0),
        ("left", "left"): (140.0, 220.0, 270.0, 350.0),
        ("right", "right"): (370.0, 220.0, 500.0, 350.0),
        ("right", "left"): (210.0, 230.0, 330.0, 350.0),
    }
    order = [("left", "right"), ("right", "right"), ("left", "left"), ("right", "left")]
    dets = [
        Detection(cam, side, boxes[(cam, side)], 0.9 - 0.1 * i)
        for i, (cam, side) in enumerate(order[:crops])
    ]
    return rig, frames, dets


def _worst_candidates(rig, dets) -> list[Candidates]:
    """The verifier's worst case: ``VerifierOptions.max_per_view`` candidates in every camera
    (the detector finds none on the bench's noise frames, so its verifier would never run):
    the passed boxes and boxes beside them."""
    out = []
    for name in rig.names:
        boxes = [np.array(d.box) for d in dets if d.camera == name] or [np.array(dets[0].box)]
        while len(boxes) < 4:
            boxes.append(boxes[0] + 15.0 * len(boxes))
        out.append(Candidates(np.full(4, 0.6), np.full(4, 0.5), np.stack(boxes[:4])))
    return out


def _stats(ms: np.ndarray) -> dict:
    return {
        "p50": float(np.percentile(ms, 50)),
        "p90": float(np.percentile(ms, 90)),
        "p99": float(np.percentile(ms, 99)),
        "max": float(ms.max()),
        "mean": float(ms.mean()),
    }


def _detector_options(cfg: BenchConfig) -> DetectorOptions:
    """Off, or (``--detector``) on every frame: beside the passed detections on the noise
    input, on the frames alone on the rendered one."""
    if not cfg.detector:
        return DetectorOptions(mode="off")
    mode = "always" if cfg.scene == "noise" else "auto"
    if cfg.detector_model is not None:
        return DetectorOptions(mode=mode, interval=1, model_path=cfg.detector_model)
    return DetectorOptions(mode=mode, interval=1)


def _tracker_options(cfg: BenchConfig, scene: _Scene, model: str) -> HandTrackerOptions:
    """The tracker the bench times: the budget's shedding off (it would change the work)."""
    return HandTrackerOptions(
        detector=_detector_options(cfg),
        model_path=_resolve(model),
        rig=scene.rig,
        threads=cfg.threads,
        budget=BudgetSettings(budget_ms=cfg.budget_ms, enabled=False),
        detection_free=not scene.noise,
        min_confidence=0.0,
    )


def _frame_index(i: int, n: int) -> int:
    """Frame ``i`` of a sequence of ``n`` played forward, back and forward again (the hands
    reverse, as hands do, instead of jumping back to where they started)."""
    period = max(2 * n - 2, 1)
    j = i % period
    return j if j < n else period - j


def _frames(tracker, scene: _Scene, cfg: BenchConfig, count: int, start: int = 0):
    """Tracks frames ``start`` .. ``start + count - 1`` of the scene (played back and forth,
    one tracker throughout: hands appear once, at the start), paced ``cfg.pace_ms`` apart;
    yields each frame's index into ``scene.frames`` and its result."""
    n = len(scene.frames)
    due = time.perf_counter()
    for i in range(start, start + count):
        if cfg.pace_ms:
            due += cfg.pace_ms / 1e3
            time.sleep(max(due - time.perf_counter(), 0.0))
        k = _frame_index(i, n)
        yield k, tracker.track(scene.frames[k], scene.detections[k], i / 30)


def bench_model(model: str, cfg: BenchConfig) -> dict:
    scene = _scene(cfg)
    rig = scene.rig
    path = _resolve(model)
    rss0 = _rss_mb()
    with HandTracker.create(_tracker_options(cfg, scene, model)) as tracker:
        for _ in _frames(tracker, scene, cfg, cfg.warmup):
            pass
        worst = _worst_candidates(rig, _inputs(4)[2])
        verifier = None if tracker.detector is None else tracker.detector.verifier
        stereo = None if tracker.detector is None else tracker.detector.stereo
        proposed = []  # and, where the cameras propose boxes to each other, the most they do
        if stereo is not None and stereo.propose_from is not None:
            n = stereo.max_proposals
            proposed = [(v, c.box[j]) for v, c in enumerate(worst) for j in range(min(n, len(c)))]
        check = None if tracker.detector is None else tracker.detector.side_check
        turns = [quarter_turns(rc.T_rig_cam) for rc in rig]
        cams = [rc.camera for rc in rig]
        rows = []
        crops = []
        for k, res in _frames(tracker, scene, cfg, cfg.frames, cfg.warmup):
            r = res.timings
            crops.append(r.crops)
            images = [scene.frames[k][name] for name in rig.names]
            v = c = 0.0
            if verifier is not None:  # its worst case, timed beside the frame
                t0 = time.perf_counter()
                verifier.propose(images, turns, verifier.refine(images, turns, worst), proposed)
                v = (time.perf_counter() - t0) * 1e3
            if check is not None:  # a frame where both hands appear in both cameras
                t0 = time.perf_counter()
                check.refine(images, cams, rig.rotations, worst)
                c = (time.perf_counter() - t0) * 1e3
            added = v if scene.noise else 0.0  # noise frames never call the verifier
            rows.append(
                (r.total_ms + added, r.preprocess_ms, r.inference_ms, r.postprocess_ms,
                 r.detector_ms + added, v, c)
            )  # fmt: skip
        rss = _rss_mb()
        detector = tracker.detector
    t = np.array(rows)
    stages = {
        "preprocess": _stats(t[:, 1]),
        "inference": _stats(t[:, 2]),
        "postprocess": _stats(t[:, 3]),
        "pre_plus_post": _stats(t[:, 1] + t[:, 3]),
    }
    if detector is not None:
        stages["detector"] = _stats(t[:, 4])
    if detector is not None and detector.verifier is not None:
        stages["verifier_worst_case"] = _stats(t[:, 5])
    new_hands = None
    if detector is not None and detector.side_check is not None:
        stages["side_check_worst_case"] = _stats(t[:, 6])
        new_hands = _stats(t[:, 0] + t[:, 6])
    return {
        "model": model,
        "path": str(path),
        "size_bytes": path.stat().st_size,
        "scene": cfg.scene,
        "rig": {
            "name": rig.name,
            "cameras": {rc.name: [rc.camera.width, rc.camera.height] for rc in rig},
        },
        "crops_per_frame": {
            str(k): int(m) for k, m in enumerate(np.bincount(crops, minlength=5)) if m
        },
        "end_to_end_ms": _stats(t[:, 0]),
        "end_to_end_new_hands_ms": new_hands,
        "stages_ms": stages,
        "detector": None
        if detector is None
        else {
            "path": str(detector.path),
            "size_bytes": detector.path.stat().st_size,
            "every_frame": True,
            "cameras": len(rig),
            "verifier": None
            if detector.verifier is None
            else {
                "path": str(detector.verifier.path),
                "size_bytes": detector.verifier.path.stat().st_size,
                "worst_case_candidates": sum(len(c) for c in worst),
                "worst_case_proposals": len(proposed),
                "worst_case_in_end_to_end": scene.noise,
            },
            "side_check": None
            if detector.side_check is None
            else {
                "weights": str(tracker.options.detector.side_check_path),
                "candidates_checked": len(detector.side_check.selected(worst)),
            },
        },
        "within_budget": float((t[:, 0] <= cfg.budget_ms).mean()),
        "rss_mb": rss,
        "rss_growth_mb": rss - rss0,
        "_samples": t[:, 0],
    }


def bench_torch(cfg: BenchConfig) -> dict | None:
    """Eager torch forward pass on the same 4 crops (inference only), where torch exists."""
    try:
        import torch

        from direg3d.assets import DEFAULT_CHECKPOINT
        from direg3d.export.graph import InferenceGraph
        from direg3d.export.onnx_export import INPUTS, example_inputs
        from direg3d.train.checkpoint import load_checkpoint
    except ImportError:
        return None
    if not DEFAULT_CHECKPOINT.is_file():
        return None
    net, norm, _ = load_checkpoint(DEFAULT_CHECKPOINT)
    torch.set_num_threads(cfg.threads)
    graph = InferenceGraph(net, norm).eval()
    ex = example_inputs(cfg.crops, 2 if cfg.crops == 4 else 0)
    args = [torch.as_tensor(ex[k]) for k in INPUTS]
    times = []
    with torch.no_grad():
        for i in range(cfg.warmup + min(cfg.frames, 200)):
            t0 = time.perf_counter()
            graph(*args)
            if i >= cfg.warmup:
                times.append((time.perf_counter() - t0) * 1e3)
    return {"model": "torch-eager", "inference_ms": _stats(np.array(times))}


def soak(cfg: BenchConfig, model: str) -> dict:
    scene = _scene(cfg)
    opts = _tracker_options(cfg, scene, model)
    marks = []
    with HandTracker.create(opts) as tracker:
        chunk = max(cfg.soak // 10, 1)
        ms = []
        for i, (_, res) in enumerate(_frames(tracker, scene, cfg, cfg.soak)):
            ms.append(res.timings.total_ms)
            if (i + 1) % chunk == 0:
                marks.append(
                    {
                        "frame": i + 1,
                        "rss_mb": round(_rss_mb(), 1),
                        "p99_ms": round(float(np.percentile(ms, 99)), 3),
                        "p50_ms": round(float(np.median(ms)), 3),
                    }
                )
                ms = []
    return {
        "soak_frames": cfg.soak,
        "model": model,
        "marks": marks,
        "rss_growth_mb": marks[-1]["rss_mb"] - marks[0]["rss_mb"],
    }


def _histogram(results: list[dict], path: Path, budget: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    hi = max(float(np.percentile(r["_samples"], 99.5)) for r in results) * 1.1
    for r in results:
        ax.hist(
            r["_samples"],
            bins=80,
            range=(0, hi),
            alpha=0.6,
            label=f"{r['model']}: p50 {r['end_to_end_ms']['p50']:.2f} ms, p99 {r['end_to_end_ms']['p99']:.2f} ms",
        )
    ax.axvline(budget, color="k", ls="--", lw=1, label=f"budget {budget:g} ms")
    ax.set_xlabel("end-to-end track() latency (ms)")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(cfg: BenchConfig) -> dict:
    if cfg.soak:
        out = soak(cfg, _models(cfg)[0])
    else:
        results = [bench_model(m, cfg) for m in _models(cfg)]
        torch_res = bench_torch(cfg) if cfg.torch_eager else None
        if cfg.png:
            _histogram(results, cfg.png, cfg.budget_ms)
        first = results[0]
        out = {
            "crops": cfg.crops,
            "scene": cfg.scene,
            "rig": first["rig"],
            "pace_ms": cfg.pace_ms,
            "crops_per_frame": first["crops_per_frame"],
            "detector": first["detector"],
            "model": first["model"],
            "end_to_end_ms": first["end_to_end_ms"],
            "end_to_end_new_hands_ms": first["end_to_end_new_hands_ms"],
            "stages_ms": first["stages_ms"],
            "within_budget": first["within_budget"],
            "budget_ms": cfg.budget_ms,
            "threads": cfg.threads,
            "frames": cfg.frames,
            "models": [{k: v for k, v in r.items() if k != "_samples"} for r in results],
            "torch_eager": torch_res,
            "machine": cpu_description(),
            "histogram": str(cfg.png) if cfg.png else None,
        }
        if len(results) > 1:
            out["ratio_p50"] = {
                f"{r['model']}/{results[-1]['model']}": r["end_to_end_ms"]["p50"]
                / results[-1]["end_to_end_ms"]["p50"]
                for r in results[:-1]
            }
    if cfg.json:
        cfg.json.parent.mkdir(parents=True, exist_ok=True)
        cfg.json.write_text(json.dumps(out, indent=1))
    return out


def main(argv: list[str] | None = None) -> None:
    d = BenchConfig()
    p = argparse.ArgumentParser(prog="direg3d-bench", description=__doc__.splitlines()[0])
    p.add_argument("--crops", type=int, default=d.crops, choices=[1, 2, 3, 4])
    p.add_argument(
        "--model",
        action="append",
        default=None,
        help="int8 (the build the tracker picks for this CPU), int8_reduce_range, int8_vnni, "
        "fp32 or a path (repeatable); default: int8 and fp32",
    )
    p.add_argument("--threads", type=int, default=d.threads)
    p.add_argument("--frames", type=int, default=d.frames)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--png", type=Path, default=d.png)
    p.add_argument("--budget-ms", type=float, default=d.budget_ms)
    p.add_argument(
        "--soak", type=int, default=0, help="frames of a soak run (memory and p99 over time)"
    )
    p.add_argument("--no-torch", action="store_true")
    p.add_argument(
        "--detector",
        nargs="?",
        const="shipped",
        default=None,
        help="also run the built-in detector on every frame (optionally: its ONNX file)",
    )
    p.add_argument("--scene", choices=["rendered", "noise"], default=d.scene)
    p.add_argument("--scene-frames", type=int, default=d.scene_frames)
    p.add_argument("--scene-seed", type=int, default=d.scene_seed)
    p.add_argument(
        "--pace-ms", type=float, default=d.pace_ms, help="start frames this far apart (0: at once)"
    )
    p.add_argument(
        "--rig",
        type=Path,
        default=None,
        help="render the scene through this rig (direg3d JSON or Kalibr camchain); default: the "
        "default rig",
    )
    a = p.parse_args(argv)
    try:
        cfg = from_namespace(
            BenchConfig,
            a,
            models=tuple(a.model or ()),
            torch_eager=not a.no_torch,
            detector=a.detector is not None,
            detector_model=None if a.detector in (None, "shipped") else Path(a.detector),
        )
        out = run(cfg)
    except ValueError as exc:
        raise SystemExit(f"direg3d-bench: {exc}") from None
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
