"""Write ``direg3d/assets/MODEL_CARD.md`` from a release's measured JSON files (nothing typed by
hand): how the shipped model was made (the data and training commands, from the data cards and
the training summary) and what it scores (test set, by distance, camera mounting, int8, latency).

    python tools/model_card.py --summary runs/w1/train_summary.json --data-card DATA/card.json \
        --test-card TEST/card.json --eval benchmarks/results/eval_test.json \
        --eval-int8 benchmarks/results/eval_test_int8.json \
        --eval-int8-vnni benchmarks/results/eval_test_int8_vnni.json \
        --roll benchmarks/results/roll_invariance.json --bench benchmarks/results/bench_4crops.json \
        --recipe recipes/finetune_w2.json --init-note "the previous release's weights (commit X)"
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from direg3d.assets import MODEL_CARD
from direg3d.synth.scene import RigDistribution
from direg3d.train.loop import CLI_FIELDS, TrainConfig

_HEADS = ("mono", "stereo")


def _load(path: Path | None) -> dict | None:
    if path is None:
        return None
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"model_card: {path}: {exc}") from None


def _frames_per_shard(card: dict, name: str) -> int:
    """A data set's shard size: its shards' seeds depend on it, so it is never guessed."""
    if card.get("frames_per_shard") is None:
        raise SystemExit(
            f"model_card: data set {name}: its card does not say frames_per_shard (merged before "
            "direg3d-synth recorded it); merge its parts again"
        )
    return int(card["frames_per_shard"])


def _baseline_flag(card: dict) -> str:
    """``--baseline-mm LOW,HIGH`` where a data set drew its baselines away from the default."""
    b = card.get("baseline_mm")
    default = [round(x * 1000, 3) for x in RigDistribution().baseline_m]
    if b is None or [float(x) for x in b] == default:
        return ""
    return f" --baseline-mm {b[0]:g},{b[1]:g}"


def synth_commands(card: dict, name: str) -> list[str]:
    """The ``direg3d-synth`` commands that made a (merged) data set."""
    parts = card.get("merged_from") or [card | {"path": name}]
    lines = [
        f"direg3d-synth --out {Path(p['path']).name} --frames {p['frames']} --seed {p['seed']} "
        f"--frames-per-shard {_frames_per_shard(p, p['path'])}{_baseline_flag(p)}"
        for p in parts
    ]
    if card.get("merged_from"):
        merged = " ".join(f"--merge {Path(p['path']).name}" for p in parts)
        lines.append(f"direg3d-synth --out {name} {merged}")
    return lines


def train_command(cfg: dict, recipe: str | None, data: str, init: str | None) -> str:
    """``direg3d-train`` with the flags a run set away from the defaults (the rest came from
    its recipe)."""
    default = TrainConfig()
    flags = [f"--data {data}"]
    if init:
        flags.append(f"--init {init}")
    if recipe:
        flags.append(f"--recipe {recipe}")
    for k in CLI_FIELDS:
        if k in ("data", "out", "init", "resume") or k not in cfg:
            continue
        v = cfg[k]
        if v != getattr(default, k) and v not in (None, ""):
            flag = "--" + k.replace("_", "-")
            flags.append(
                flag if v is True else f"{flag} {v:g}" if isinstance(v, float) else f"{flag} {v}"
            )
    return "direg3d-train " + " ".join(flags)


def _row(name: str, r: dict) -> str:
    return (
        f"| {name} | {r['mkpe_mm']:.2f} | {r['auc_0_50']:.3f} | {r['mpjpe_root_relative_mm']:.2f} "
        f"| {r['pa_mpjpe_mm']:.2f} | {r['count']} |"
    )


def _synth_commands(cards: list[dict], paths: list[str], flag: str) -> list[str]:
    """The ``direg3d-synth`` command of each data set of a detector or verifier run (``flag``:
    what it stored besides the crops), empty-frame sets with their ``--hands-p``."""
    out = []
    for card, path in zip(cards, paths, strict=False):
        hp = card.get("scene", {}).get("hand_count_p")
        extra = f" --hands-p {','.join(f'{x:g}' for x in hp)}" if hp and hp[0] == 1 else ""
        shards = card.get("frames_per_shard")
        extra = (f" --frames-per-shard {shards}" if shards else "") + f" {flag}{extra}"
        if card.get("detector_canvas") not in (None, 160):
            extra = f" --detector-size {card['detector_canvas']}{extra}"
        out.append(
            f"direg3d-synth --out {Path(path).name} --frames {card.get('frames')} --seed "
            f"{card.get('seed')}{extra}"
        )
    return out


def _run_command(
    prog: str, cfg: dict, numbers: tuple[str, ...], words: tuple[str, ...] = ()
) -> str:
    """A detector or verifier training command from its run's config: ``numbers`` and
    ``words`` (its other options) all spelt out, so that the command stays right when the
    defaults move; the widths, the initial weights and the wall-time budget where set."""
    flags = [f"--data {Path(p).name}" for p in cfg["data"]]
    flags += [f"--steps {cfg['steps']}", f"--batch-size {cfg['batch_size']}"]
    flags += [f"--{k.replace('_', '-')} {cfg[k]:g}" for k in numbers if k in cfg]
    if "widths" in cfg:
        flags.append("--widths " + " ".join(str(w) for w in cfg["widths"]))
    flags += [f"--{k.replace('_', '-')} {cfg[k]}" for k in words if k in cfg]
    if cfg.get("init"):
        flags.append(f"--init {Path(cfg['init']).name}")
    if cfg.get("max_minutes"):
        flags.append(f"--max-minutes {cfg['max_minutes']:g}")
    return f"{prog} " + " ".join(flags)


def verifier_lines(a: argparse.Namespace) -> list[str]:
    """The hand verifier's paragraph, from its release files (none given: none)."""
    summary, export = _load(a.verifier_summary), _load(a.verifier_export)
    if summary is None or export is None:
        return []
    cfg = summary["config"]
    cards = _load(a.verifier_data_cards) or []
    lines = [
        "",
        f"The hand verifier: `HandVerifierNet` widths {cfg['widths']}, head "
        f"{cfg.get('head', 'mean')}, on 64x64 patches of each "
        f"candidate: {export['parameters']:,} parameters, {export['macs_per_patch'] / 1e6:.1f} M "
        f"multiply-adds a patch; int8 {export['size_bytes']['int8'] / 1e3:.0f} kB; four patches "
        f"p50 {export['latency_4_patches_ms']['int8']['p50']:.2f} ms (int8).",
        "",
        "```",
    ]
    lines += _synth_commands(cards, cfg["data"], "--verifier-patches")
    run = {"head": "mean"} | cfg  # runs from before the head was a choice: the average
    best = summary["best"]
    lines += [
        _run_command("direg3d-train-verifier", run, ("lr", "side_weight", "box_weight"), ("head",)),
        "direg3d-export --verifier verifier.pt --int8 --calibration "
        f"{Path(cfg['data'][0]).name} --threshold-data "
        f"{Path(export.get('threshold_data', 'VAL')).name}",
        "```",
        "",
        f"- {summary['train_patches']:,} training patches, {summary['steps_run']} steps in "
        f"{summary['wall_s'] / 60:.1f} min; kept: step {best['step']} (held out, on the "
        f"detector's own candidates: hand accuracy {best['hand_accuracy']:.3f} against the "
        f"detector score's {best['detector_hand_accuracy']:.3f}, side accuracy "
        f"{best['side_accuracy']:.3f} against the detector's {best['detector_side_accuracy']:.3f}, "
        f"box IoU {best['box_iou_before']:.3f} -> {best['box_iou_after']:.3f}).",
    ]
    if export.get("options"):
        o = export["options"]
        lines.append(
            f"- Chosen on `{Path(export['threshold_data']).name}`: score weight "
            f"{o['score_weight']:g}, the detector's side weight {o['detector_side_weight']:g}, "
            f"threshold {export['threshold']:g} on the combined score."
        )
    return lines


def detector_lines(a: argparse.Namespace) -> list[str]:
    """The built-in hand detector's section, from its release files (none given: no section)."""
    summary, export = _load(a.detector_summary), _load(a.detector_export)
    ev, bench, demo = _load(a.detector_eval), _load(a.detector_bench), _load(a.detector_demo)
    if summary is None:
        return []
    cfg = summary["config"]
    cards = _load(a.detector_data_cards) or []
    lines = ["", "## The hand detector", ""]
    side = summary.get("canvas_size", 160)  # runs before the canvas size was a setting: 160
    lines += [
        f"`HandDetectorNet` widths {cfg['widths']} on {side}x{side} upright canvases: "
        f"{export['parameters']:,} parameters, {export['macs_per_canvas'] / 1e6:.1f} M "
        f"multiply-adds a canvas; int8 {export['size_bytes']['int8'] / 1e3:.0f} kB, fp32 "
        f"{export['size_bytes']['fp32'] / 1e3:.0f} kB.",
        "",
        "```",
    ]
    lines += _synth_commands(cards, cfg["data"], "--detector-frames")
    numbers = ("lr", "offset_weight", "size_weight", "side_weight")
    lines += [
        _run_command("direg3d-train-detector", cfg, numbers),
        "direg3d-export --detector detector.pt --int8",
        "```",
        "",
        f"- {summary['train_images']} training images ({summary['images']} with the held-out "
        f"{summary['val_images']}), {cfg['steps']} steps in {summary['wall_s'] / 60:.1f} min; "
        f"kept: step {summary['best']['step']} (best AP50 + side accuracy held out).",
    ]
    if a.detector_init_note:
        lines.append(f"- Initial weights: {a.detector_init_note}.")
    if export.get("threshold_data"):
        lines.append(
            f"- Threshold {export['threshold']:g}, chosen on the held-out set "
            f"`{Path(export['threshold_data']).name}` (`direg3d-export --threshold-data`): of "
            "the thresholds with at most 50 false hands per 1000 empty frames, the best worse "
            "of recall and precision."
        )
    if ev:
        lines += [
            "",
            f"Test set (`direg3d-eval --detector`, {ev['images']} images, {ev['required_hands']} "
            f"hands to find, {ev['empty_frames']} frames without a hand; {ev['build']} build, "
            f"threshold {ev['threshold']:g}):",
            "",
            "| decoding | recall@0.5 | precision@0.5 | AP50 | side accuracy | false hands / 1000 "
            "empty frames |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        runtime = "cross-view confirmation" if "stereo" in ev else ""
        steps = [
            n for n, k in (("verifier", "verifier"), ("side check", "side_check")) if ev.get(k)
        ]
        if steps:
            runtime = ", ".join(steps) + " and cross-view confirmation"
        rows = [(f"{runtime} (the runtime's)", ev)]
        if "each_camera_alone" in ev:
            rows.append(("each camera alone" + "".join(f", {n}" for n in steps),
                         ev["each_camera_alone"]))  # fmt: skip
        if ev.get("without_side_check"):
            rows.append(("without the side check", ev["without_side_check"]))
        alone = _load(a.detector_eval_alone)
        if alone and ev.get("verifier"):
            rows.append(("without the verifier: cross-view confirmation", alone))
            rows.append(("without the verifier: each camera alone", alone["each_camera_alone"]))
        lines += [
            f"| {name} | {r['recall_iou50']:.4f} | {r['precision_iou50']:.4f} | {r['ap50']:.4f} | "
            f"{r['side_accuracy']:.4f} | {r['false_hands_per_1000_empty_frames']:.2f} |"
            for name, r in rows
        ]
        lines += [
            "",
            "Recall by wrist distance: "
            + ", ".join(
                f"{r['low']:g}-{r['high']:g} m {r['recall']:.3f} ({r['count']})"
                for r in ev["recall_by_distance_m"]
                if r["count"]
            )
            + ".",
        ]
    if ev and ev.get("side_check"):
        w = ev["side_check"]["weights"]
        lines += [
            "",
            "The side check (`runtime/side_check.py`): each new hand's crop run through the hand "
            "model as a right and as a left hand; weights fitted by `tools/fit_side_check.py` on "
            f"{w['fitted_on']}.",
        ]
    lines += verifier_lines(a)
    quest = _load(a.detector_quest)
    if quest:
        lines += [
            "",
            f"Through a real Quest-3-like rig (1280x1024, cameras rolled about 90 degrees; "
            f"{quest['images']} images, {quest['required_hands']} hands): recall "
            f"{quest['recall_iou50']:.4f}, precision {quest['precision_iou50']:.4f}, AP50 "
            f"{quest['ap50']:.4f}, side accuracy {quest['side_accuracy']:.4f}.",
        ]
    if bench:
        e2e, det = bench["end_to_end_ms"], bench["stages_ms"]["detector"]
        rendered = bench.get("scene") == "rendered"
        what = (
            "a rendered two-hand sequence tracked from its frames alone, the detector on both "
            "frames of every frame, crops per frame "
            + ", ".join(f"{k}: {v}" for k, v in bench.get("crops_per_frame", {}).items())
            if rendered
            else "noise frames, detection on both frames of every frame plus four crops"
        )
        lines += [
            "",
            f"`direg3d-bench --crops 4 --detector` ({what}; {bench['model']}): end to end p50 "
            f"{e2e['p50']:.2f} / p99 {e2e['p99']:.2f} ms, detector stage p50 {det['p50']:.2f} / "
            f"p99 {det['p99']:.2f} ms; on {bench.get('machine', {}).get('cpu', '?')}.",
        ]
        worst = bench["stages_ms"].get("verifier_worst_case")
        if worst:
            proposals = (bench["detector"].get("verifier") or {}).get("worst_case_proposals")
            looked = "four candidates a camera" + (
                f" and {proposals} boxes the cameras propose to each other" if proposals else ""
            )
            how = (
                "timed beside each frame (the frames' own candidates are in the figures above)"
                if rendered
                else "included in the detector stage and the end-to-end figure"
            )
            lines[-1] += (
                f" The verifier's worst case ({looked}), {how}: p50 "
                f"{worst['p50']:.2f} / p99 {worst['p99']:.2f} ms."
            )
        check = bench["stages_ms"].get("side_check_worst_case")
        if check:
            new = bench["end_to_end_new_hands_ms"]
            lines[-1] += (
                f" A frame where new hands appear also pays the side check, at worst (two new "
                f"candidates a camera, each run both ways) p50 {check['p50']:.2f} / p99 "
                f"{check['p99']:.2f} ms: end to end p50 {new['p50']:.2f} / p99 {new['p99']:.2f} ms."
            )
        without = _load(a.detector_bench_without)
        if without:
            w = without["end_to_end_ms"]
            lines[-1] += (
                f" Without the detector, the same run on the same machine: p50 {w['p50']:.2f} / "
                f"p99 {w['p99']:.2f} ms."
            )
        lat = export.get("latency_pair_ms", {})
        if lat:
            lines[-1] += (
                " The network alone on a frame pair: "
                + ", ".join(f"{k} p50 {v['p50']:.2f} ms" for k, v in lat.items())
                + "."
            )
    if demo:
        lines += ["", "`direg3d-demo --sequences N`:", ""]
        lines += [
            "| boxes | MKPE mm | mono | stereo | hand-frames missed | tracked on the other hand "
            "| held under the other hand (MKPE mm) |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for name, d in demo.items():
            other = d.get("hand_frames_on_other_hand")  # demos from before it was counted: none
            other = "-" if other is None else f"{other} of {d['hands_tracked']}"
            held = d.get("hand_frames_held_occluded")  # likewise
            held = "-" if not held else f"{held} ({d['mkpe_held_occluded_mm']})"
            lines.append(
                f"| {name} | {d['mkpe_mm']} | {d['mkpe_mono_mm']} | {d['mkpe_stereo_mm']} | "
                f"{d['hand_frames_missed']} of {d['hand_frames_visible']} | "
                f"{other} | {held} |"
            )
    return lines


def _average_lines(summary: dict, weights: str | None) -> list[str]:
    """The run's weight average against its last step's weights on the held-out frames, and
    which of the two the release shipped (``weights``: "last" or "average")."""
    avg = summary.get("weight_average")
    if weights not in (None, "last", "average"):
        raise SystemExit(f"model_card: weights: expected 'last' or 'average', got {weights!r}")
    if weights == "average" and not avg:
        raise SystemExit("model_card: weights 'average', but the summary has no weight_average")
    if not avg:
        return []
    last = summary["history"][-1]
    shipped = "the average" if weights == "average" else "the last step's weights"
    return [
        f"- Weight average (ema_decay {avg['decay']:g}) at step {avg['step']}: held-out MKPE "
        f"{avg['val_mono_mkpe_mm']:.2f} mono / {avg['val_stereo_mkpe_mm']:.2f} stereo mm, the "
        f"last step's weights {last['val_mono_mkpe_mm']:.2f} / {last['val_stereo_mkpe_mm']:.2f}; "
        f"shipped: {shipped}."
    ]


def write_card(a: argparse.Namespace) -> str:
    summary, data, test = _load(a.summary), _load(a.data_card), _load(a.test_card)
    ev, roll, bench = _load(a.eval), _load(a.roll), _load(a.bench)
    cfg = summary["config"]
    net = ev.get("network", {})
    lines = ["# direg3d default model", ""]
    lines += [
        "Generated by `tools/model_card.py` from the measured JSON files of this release.",
        "",
        f"Backbone `{net.get('backbone', cfg.get('backbone') or '?')}`, 2D keypoint head "
        f"{'yes' if net.get('keypoints_2d') else 'no'}, reported keypoints "
        f"{1 - net.get('keypoints_param_weight', 0):.2f} x the keypoint head + "
        f"{net.get('keypoints_param_weight', 0):.2f} x the hand layer; hand template "
        f"`{a.template}`.",
        "",
        "## How it was made",
        "",
        "```",
        *synth_commands(data, Path(cfg["data"]).name),
        train_command(cfg, a.recipe, Path(cfg["data"]).name, a.init_name),
        "```",
        "",
        f"- Training data: {data['frames']} frames, {data['crops']} crops, "
        f"{data['stereo_pairs']} stereo pairs (generator {data.get('generator_version')}); "
        f"{100 * cfg.get('val_fraction', 0.03):g}% of the frames held out for validation.",
        f"- Initial weights: {a.init_note}." if a.init_note else "- Trained from scratch.",
        f"- {summary['steps']} steps in {summary['wall_s'] / 60:.1f} min on "
        f"{summary['machine'].get('cpu', '?')} ({summary['machine'].get('cores', '?')} cores, "
        f"{', '.join(summary['machine'].get('isa', []))}), bf16 autocast "
        f"{cfg.get('bf16', 'auto')}; best validation mono MKPE "
        f"{summary['best_val_mono_mkpe_mm']:.2f} mm.",
        *_average_lines(summary, a.weights),
        "",
        "## Test set",
        "",
        f"A fresh set of a seed never trained on: `direg3d-synth --frames {test['frames']} "
        f"--seed {test['seed']} --frames-per-shard {_frames_per_shard(test, 'test')}` "
        f"({test['crops']} crops, {test['stereo_pairs']} stereo pairs).",
        "",
        "| head | MKPE mm | AUC 0-50 | root-rel. MPJPE mm | PA-MPJPE mm | n |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, path in (
        ("", a.eval),
        (", int8 ONNX", a.eval_int8),
        (", int8 VNNI", a.eval_int8_vnni),
    ):
        rep = _load(path)
        for head in _HEADS if rep else ():
            if head in rep:
                lines.append(_row(head + name, rep[head]))
    reg = ev.get("regressed", {})
    for head in _HEADS:
        if head in reg:
            lines.append(_row(f"{head}, 3D heads alone (no ray fusion)", reg[head]))
    lines += ["", "By wrist distance from the camera (MKPE mm, count):", ""]
    lines += [
        "| head | "
        + " | ".join(f"{r['low']:g}-{r['high']:g} m" for r in ev["mono"]["by_distance_m"])
        + " | 0.2-0.7 m |",
        "| --- |" + " --- |" * (len(ev["mono"]["by_distance_m"]) + 1),
    ]
    for head in _HEADS:
        if head in ev:
            cells = [f"{r['mkpe_mm']:.2f} ({r['count']})" for r in ev[head]["by_distance_m"]]
            lines.append(
                f"| {head} | " + " | ".join(cells) + f" | {ev[head]['mkpe_within_0.7m_mm']:.2f} |"
            )
    if "mono" in ev and "scale_floor_mm" in ev["mono"]:
        lines += [
            "",
            f"Mono scale floor (an oracle that knows the hand in the image, assuming a mean-size "
            f"hand): {ev['mono']['scale_floor_mm']:.2f} mm; with the true hand size "
            f"(`HandTrackerOptions(hand_size_m=...)`): {ev['mono']['mkpe_known_shape_prior_mm']:.2f}"
            " mm.",
        ]
    if roll:
        lines += [
            "",
            "## Camera mounting",
            "",
            f"`benchmarks/roll_invariance.py`: the same {roll['frames']} scenes (seed "
            f"{roll['seed']}) through the default rig with both cameras rolled, and through a "
            "real Quest-3-like rig (1280x1024, 64 mm baseline, cameras rolled about 90 degrees "
            "and canted 16 degrees down).",
            "",
            "| rig | mono MKPE mm | stereo MKPE mm | mono ratio | stereo ratio |",
            "| --- | --- | --- | --- | --- |",
        ]
        for name, row in roll["rigs"].items():
            ratio = (
                "ratio_to_roll0" if "ratio_to_roll0" in row.get("mono", {}) else "quest_to_default"
            )
            lines.append(
                f"| {name} | {row['mono']['mkpe_mm']:.2f} | {row['stereo']['mkpe_mm']:.2f} | "
                f"{row['mono'][ratio]:.3f} | {row['stereo'][ratio]:.3f} |"
            )
    if bench:
        scene = (
            ", a rendered two-hand sequence with the hands' true boxes"
            if bench.get("scene") == "rendered"
            else ""
        )
        lines += [
            "",
            "## Latency",
            "",
            f"`direg3d-bench --crops 4` (two hands x two cameras{scene}):",
            "",
        ]
        for r in bench.get("models", []):
            e2e, inf = r["end_to_end_ms"], r["stages_ms"]["inference"]
            lines.append(
                f"- `{r['model']}` ({r['size_bytes'] / 1e6:.1f} MB): end to end p50 "
                f"{e2e['p50']:.2f} / p99 {e2e['p99']:.2f} ms (inference p50 {inf['p50']:.2f}), "
                f"{r['within_budget']:.1%} of {bench['frames']} frames within "
                f"{bench['budget_ms']:g} ms."
            )
        lines.append(f"- Measured on {bench.get('machine', {}).get('cpu', '?')}.")
    lines += detector_lines(a)
    lines += [
        "",
        "## Limits",
        "",
        "- Every figure is on synthetic data of direg3d's own generator; real rigs, motion and "
        "photos are tested outside this repository.",
        "- A hand seen by one camera shows its angular size, not its metric size: mono depth "
        "assumes the mean hand (see the scale floor) unless the tracker knows the user's hand "
        "size or learns it from stereo frames.",
        "",
    ]
    text = "\n".join(lines)
    Path(a.out).write_text(text)
    return text


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name in ("summary", "data-card", "test-card", "eval"):
        p.add_argument(f"--{name}", type=Path, required=True)
    for name in ("eval-int8", "eval-int8-vnni", "roll", "bench"):
        p.add_argument(f"--{name}", type=Path, default=None)
    # the hand detector's section: its training summary, export report, eval section, bench
    # with --detector, and {boxes name: demo summary}
    for name in (
        "detector-summary",
        "detector-export",
        "detector-eval",
        "detector-bench",
        "detector-quest",
        "detector-bench-without",
        "detector-eval-alone",
        "verifier-summary",
        "verifier-export",
        "verifier-data-cards",
    ):
        p.add_argument(f"--{name}", type=Path, default=None)
    p.add_argument("--detector-demo", type=Path, default=None, help="JSON {boxes: demo summary}")
    p.add_argument("--detector-init-note", default="", help="where its initial weights came from")
    p.add_argument(
        "--detector-data-cards", type=Path, default=None, help="JSON list of its data sets' cards"
    )
    p.add_argument("--recipe", default=None, help="the recipe file the run used")
    p.add_argument("--init-name", default=None, help="the --init the card shows")
    p.add_argument("--init-note", default="", help="where the initial weights came from")
    p.add_argument(
        "--hand-release",
        type=Path,
        default=None,
        help="JSON {recipe, init_name, init_note, weights} that tools/release.sh wrote (the "
        "flags above override it), so a later run of this tool tells the hand model's story alike",
    )
    p.add_argument(
        "--weights",
        choices=("last", "average"),
        default=None,
        help="which of the run's weights shipped: its last step's or its weight average",
    )
    p.add_argument("--template", default="direg3d-builtin-hand-v2")
    p.add_argument("--out", type=Path, default=MODEL_CARD)
    a = p.parse_args(argv)
    for key, value in (_load(a.hand_release) or {}).items():
        known = ("recipe", "init_name", "init_note", "weights")
        if key in known and value and not getattr(a, key):
            setattr(a, key, value)
    write_card(a)


if __name__ == "__main__":
    main()
