"""Write ``direg3d/assets/MODEL_CARD.md`` from the measured results (nothing typed by hand).

    python benchmarks/model_card.py --train benchmarks/results/stages/stage1.json \
        --train benchmarks/results/stages/stage2.json \
        --eval benchmarks/results/eval_test.json --ood benchmarks/results/eval_ood.json \
        --export benchmarks/results/export_report.json --ablations benchmarks/results/ablations.json \
        --data-card benchmarks/results/data_cards/train_huge.json \
        --test-card benchmarks/results/data_card_test_s999.json

Stage summaries (``train_summary.json`` of each run) and training-data cards are kept in
``benchmarks/results/stages/`` and ``benchmarks/results/data_cards/`` so that a release does not
depend on run folders of an earlier machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import re
from pathlib import Path

from direg3d.assets import MODEL_CARD
from direg3d.synth.cli import SynthCommand
from direg3d.train.loop import TrainConfig
from direg3d.train.losses import LossWeights


def _load(p: Path | None) -> dict | None:
    return json.loads(p.read_text()) if p and p.is_file() else None


def _row(name: str, r: dict) -> str:
    return (
        f"| {name} | {r['mkpe_mm']:.2f} | {r['auc_0_50']:.3f} | {r['mpjpe_root_relative_mm']:.2f} "
        f"| {r['pa_mpjpe_mm']:.2f} | {r['count']} |"
    )


def _weight_flags(weights: dict) -> str:
    """``--w-*`` flags of the loss weights a stage set away from today's defaults (a weight the
    stage's config lacks did not exist then and is described separately)."""
    default = LossWeights().to_dict()
    return "".join(
        f" --w-{k.replace('_', '-')} {v:g}"
        for k, v in weights.items()
        if k in default and k != "keypoints_relative" and v != default[k]
    )


def _config_flags(cfg: dict) -> str:
    """Flags of the optimiser and time-limit settings a stage set away from ``TrainConfig``'s
    defaults (a setting the stage's config lacks did not exist then)."""
    flags = "".join(
        f" --{k.replace('_', '-')} {cfg[k]:g}"
        for k in ("weight_decay", "max_minutes")
        if k in cfg and cfg[k] != getattr(TrainConfig, k)
    )
    if cfg.get("schedule", TrainConfig.schedule) != TrainConfig.schedule:
        flags += f" --schedule {cfg['schedule']}"
    if cfg.get("preload"):
        flags += " --preload"
    if cfg.get("decoder") is False:
        flags += " --no-decoder"
    if cfg.get("keypoints_2d"):
        flags += " --keypoints-2d"
    if cfg.get("train_only"):
        flags += f" --train-only {cfg['train_only']}"
    scale = cfg.get("lr_2d_head_scale", TrainConfig.lr_2d_head_scale)
    if cfg.get("keypoints_2d") and scale != TrainConfig.lr_2d_head_scale:
        flags += f" --lr-2d-head-scale {scale:g}"
    if cfg.get("init_2d_head"):
        flags += f" --init-2d-head {cfg['init_2d_head']}"
    return flags


def _decoder_text(cfg: dict) -> str:
    """How a stage used the mesh decoder (a training aid)."""
    if cfg.get("decoder") is False:
        return "no mesh decoder"
    return f"mesh decoder on {cfg.get('decoder_rows', 0) or 'all'} crops per batch"


def _machine(train: dict) -> str:
    """Where a stage trained, as its summary recorded it (``direg3d.machine``), or ''."""
    m = train.get("machine")
    if not m:
        return ""
    device = m.get("device", "cpu")
    isa = ", ".join(m.get("isa", [])) or "no ISA flags read"
    where = f"{m['cpu']}, {m['cores']} cores ({isa})"
    return f" on {where}" + ("" if device == "cpu" else f" with {device}")


def _synth_flags(card: dict) -> str:
    """The ``direg3d-synth`` flags that made a (not merged) data set: the random stream depends
    on the shard size, so a set is reproduced only with the same ``--frames-per-shard``."""
    fps = card.get("frames_per_shard")
    shard = f" --frames-per-shard {fps}" if fps and fps != SynthCommand.frames_per_shard else ""
    return f"--frames {card['frames']} --seed {card['seed']}{shard}"


def _data_line(name: str, dc: dict) -> str:
    """One line of the training-data section: the data set ``name`` (its folder, as the stages'
    ``--data`` name it) and what its card says."""
    if "merged_from" in dc:
        parts = ", ".join(
            f"seed {m['seed']} ({m['frames']} frames, {m['crops']} crops)"
            for m in dc["merged_from"]
        )
        return (
            f"- Data `{name}`: `direg3d-synth --merge` of {parts}: {dc['frames']} frames, "
            f"{dc['hands']} hands, {dc['crops']} crops, {dc['stereo_pairs']} stereo pairs "
            f"(generator {dc['generator_version']})."
        )
    return (
        f"- Data `{name}`: `direg3d-synth {_synth_flags(dc)}` "
        f"({dc['hands']} hands, {dc['crops']} crops, {dc['stereo_pairs']} stereo pairs; generator "
        f"{dc['generator_version']})."
    )


def _data_lines(cards: list[Path]) -> list[str]:
    """The training-data section, one line per card; a data set is named by the folder of its
    ``card.json``, or by the stem of a kept card (``data_cards/<name>.json``)."""
    lines = []
    for path in cards:
        dc = _load(path)
        if dc is None:
            raise SystemExit(f"--data-card: expected a card JSON file, got {str(path)!r}")
        lines.append(_data_line(path.parent.name if path.name == "card.json" else path.stem, dc))
    if not lines:
        return ["- Data: see the training summaries."]
    return [
        *lines,
        "- 3 % of each data set's frames are held out for validation; each stage's `--data` "
        "below names the data set it read.",
    ]


def _stage_number(path: Path, default: int) -> int:
    """N of a ``stageN.json`` stage summary; ``default`` (its place in the list) otherwise."""
    m = re.fullmatch(r"stage(\d+)", Path(path).stem)
    return int(m.group(1)) if m else default


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--train", type=Path, action="append", default=[], help="training summary, per stage"
    )
    for k in (
        "eval",
        "ood",
        "export",
        "ablations",
        "test_card",
        "ood_card",
        "backbones",
        "breakdown",
        "train_eval",
        "eval_int8",
        "eval_int8_vnni",
    ):
        p.add_argument(f"--{k.replace('_', '-')}", type=Path, default=None)
    p.add_argument(
        "--data-card",
        type=Path,
        action="append",
        default=[],
        help="card JSON of a training data set the stages read (repeat for several)",
    )
    p.add_argument(
        "--variant-eval",
        action="append",
        default=[],
        help="BACKBONE=EVAL_JSON: test accuracy of a trained variant for the backbone table",
    )
    p.add_argument("--out", type=Path, default=MODEL_CARD)
    p.add_argument(
        "--shipped",
        default="the last stage's best by validation mono MKPE",
        help="which checkpoint ships, in words",
    )
    a = p.parse_args()
    stages = [_load(t) for t in a.train]
    # a stage is numbered by its file (stages/stageN.json); gaps are stages that did not ship
    numbers = [_stage_number(t, i) for i, t in enumerate(a.train, 1)]
    ev, ood = _load(a.eval), _load(a.ood)
    exp, abl = _load(a.export), _load(a.ablations)
    tc = _load(a.test_card)
    train_lines = []
    total_min = 0.0
    for k, (i, train) in enumerate(zip(numbers, stages, strict=True)):
        skipped = range(numbers[k - 1] + 1 if k else i, i)
        for n in skipped:
            train_lines.append(
                f"- Stage {n}: trained, not shipped (its validation did not beat the stage before; "
                "`benchmarks/results/not_shipped/`); the next stage starts from the one before it."
            )
        cfg = train["config"]
        init = f" --init {cfg['init']}" if cfg.get("init") else ""
        # an empty backbone with --init means the checkpoint's own (no flag given)
        backbone = f" --backbone {cfg['backbone']}" if cfg.get("backbone") else ""
        flags = _weight_flags(cfg.get("weights", {})) + _config_flags(cfg)
        w_rel = cfg.get("weights", {}).get("keypoints_relative")
        rel = f"wrist-relative keypoint L1 weight {w_rel:g}" if w_rel else "no wrist-relative L1"
        last = train["history"][-1] if train.get("history") else {}
        rr = (
            f", last validation root-relative MPJPE mono {last['val_mono_rr_mm']:.2f} / stereo "
            f"{last['val_stereo_rr_mm']:.2f} mm"
            if "val_mono_rr_mm" in last
            else ""
        )
        total_min += train["wall_s"] / 60
        train_lines += [
            f"- Stage {i}: `direg3d-train --data {Path(str(cfg.get('data'))).name} --steps {cfg.get('steps')} --batch {cfg.get('batch')} --pairs {cfg.get('pairs')} --lr {cfg.get('lr')} --warmup {cfg.get('warmup')}{backbone} --seed {cfg.get('seed')}{init}{flags}` ({_decoder_text(cfg)}; {rel}): {train['steps']} steps, {train['wall_s'] / 60:.1f} min{_machine(train)}, best validation mono MKPE {train['best_val_mono_mkpe_mm']:.2f} mm{rr}.",
        ]
        if train.get("wall_note"):
            train_lines.append(f"  ({train['wall_note']}.)")
    if stages:
        unrecorded = [str(i) for i, t in zip(numbers, stages, strict=True) if not t.get("machine")]
        gpu = any(t.get("machine", {}).get("device", "cpu") != "cpu" for t in stages)
        where = (
            f"; stages {', '.join(unrecorded)} did not record their machine (2-core {platform.machine()} CPUs)"
            if unrecorded
            else ""
        )
        train_lines.append(
            f"- Total wall time of the stages above {total_min:.1f} min (torch {__import__('torch').__version__}){where}; {'a GPU for some stages' if gpu else 'no GPU'}. Checkpoint shipped: {a.shipped}."
        )
    lines = [
        "# direg3d default model",
        "",
        "Generated by `benchmarks/model_card.py` from the measured JSON files it names.",
        "",
        "## Training",
        "",
        *_data_lines(a.data_card),
        *train_lines,
        "- Loss curves: `docs/images/loss_curves.png`.",
        "",
        "## Test set",
        "",
        f"`direg3d-synth {_synth_flags(tc)}` (seed never used in training): {tc['hands']} hands, {tc['crops']} crops, {tc['stereo_pairs']} stereo pairs."
        if tc
        else "",
        "",
        "| head | MKPE mm | AUC 0-50 | root-rel. MPJPE mm | PA-MPJPE mm | n |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    if ev:
        lines.append(_row("mono", ev["mono"]))
        if "stereo" in ev:
            lines.append(_row("stereo", ev["stereo"]))
        e8 = _load(a.eval_int8)
        if e8:  # the model the runtime ships, on the same crops
            lines += [_row(f"{h}, int8 ONNX", e8[h]) for h in ("mono", "stereo") if h in e8]
        e8v = _load(a.eval_int8_vnni)
        if e8v:  # the build the runtime picks on VNNI CPUs, measured on one
            lines += [
                _row(f"{h}, int8 ONNX, VNNI build", e8v[h]) for h in ("mono", "stereo") if h in e8v
            ]
        reg = ev.get("regressed")
        if reg:  # the 3D heads before the fusion with the 2D head's rays
            lines += [
                _row(f"{h}, 3D head alone (no ray fusion)", reg[h])
                for h in ("mono", "stereo")
                if h in reg
            ]
        m = ev["mono"]
        lines += [""]
        if reg:
            k2 = ev["keypoints_2d"]
            fusion = ev["ray_fusion"]
            lines.append(
                "- mono / stereo rows: the 3D heads' keypoints fused with the 2D head's rays "
                "(`direg3d/geometry/ray_fusion.py`: mono moves each keypoint across its ray, "
                "stereo triangulates it against the prediction), as the runtime gives them; "
                f"2D head on the test crops: {k2['mean_px']:.2f} px mean, {k2['median_px']:.2f} px "
                f"median ({k2['l1_per_axis_px']:.2f} px L1 per axis), ray scale "
                f"{fusion['spread_scale']} x the heatmap spread (at least {fusion['min_sigma_px']} px)."
            )
        w = ev.get("network", {}).get("keypoints_param_weight", 0.0)
        if w:
            lines.append(
                f"- The 3D keypoints fused are {1 - w:g} x the keypoint head's + {w:g} x the hand "
                "layer's (`NetworkConfig.keypoints_param_weight`, chosen on a fresh validation "
                "set with `benchmarks/ray_fusion_scale.py`)."
            )
        if e8v:
            host = e8v.get("machine", {})
            lines.append(
                "- int8 ONNX: `direg3d_int8.onnx` (7-bit weights, `reduce_range`), what the runtime "
                "runs on CPUs without VNNI, where 8-bit u8s8 products can saturate; VNNI build: "
                "`direg3d_int8_vnni.onnx` (8-bit weights), what it runs on CPUs with VNNI "
                f"(measured on {host.get('cpu', 'a host not recorded')}, "
                f"{', '.join(host.get('isa', [])) or 'ISA not recorded'})."
            )
        lines += [
            f"- Mono scale floor (oracle knowing the hand in the image, assuming a mean-size hand): {m['scale_floor_mm']:.2f} mm on the same crops (mean wrist distance from the camera {m['mean_wrist_distance_m']:.2f} m).",
            f"- Mono MKPE with the true hand scale (known-shape mode, scaled about the camera centre by true / predicted hand size): {m['mkpe_known_shape_mm']:.2f} mm; by true / mean hand size (what `HandTrackerOptions.hand_size_m` does): {m.get('mkpe_known_shape_prior_mm', float('nan')):.2f} mm.",
        ]
        if "stereo" in ev:
            lines.append(
                f"- The stereo hands seen mono from their first view: {ev['stereo']['mono_same_hands_mkpe_mm']:.2f} mm."
            )
    te = _load(a.train_eval)
    if te and ev:
        val_share = (
            stages[-1]["config"].get("val_fraction", TrainConfig.val_fraction)
            if stages
            else TrainConfig.val_fraction
        )
        lines += [
            "",
            "## Generalisation gap",
            "",
            f"The same model on {'the first ' + str(te['first_frames']) if te.get('first_frames') else 'all'} frames of its training set (`direg3d-eval --first-frames`; about {100 * (1 - val_share):.0f} % of them trained on, the rest the last stage's validation share) against the test set above. Where the training frames score much better, the network is fitting its training hands rather than generalising, and more varied data helps it more than more steps.",
            "",
            "| head | data | MKPE mm | AUC 0-50 | root-rel. MPJPE mm | PA-MPJPE mm | n |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for head in ("mono", "stereo"):
            for name, rep in (("training frames", te), ("test set", ev)):
                if head in rep:
                    lines.append(_row(f"{head} | {name}", rep[head]))
        lines.append("")
        lines.append(
            f"- Mono scale floor on the training frames: {te['mono']['scale_floor_mm']:.2f} mm (test set: {ev['mono']['scale_floor_mm']:.2f} mm)."
        )
    if ood:
        lines += [
            "",
            "## Out-of-distribution rig (800x600, f = 300 px, other lens)",
            "",
        ]
        oc = _load(a.ood_card)
        if oc:
            lines += [
                f"`direg3d-synth {_synth_flags(oc)} --rig direg3d/assets/rig_ood_800x600.json`: "
                f"{oc['hands']} hands, {oc['crops']} crops, {oc['stereo_pairs']} stereo pairs.",
                "",
            ]
        lines += [
            "| head | MKPE mm | AUC 0-50 | root-rel. MPJPE mm | PA-MPJPE mm | n |",
            "| --- | --- | --- | --- | --- | --- |",
            _row("mono", ood["mono"]),
        ]
        if "stereo" in ood:
            lines.append(_row("stereo", ood["stereo"]))
    if abl:
        lines += [
            "",
            "## Ablations",
            "",
            "`full`, `no_metadata`, `no_decoder`: trained for 1000 steps of the 8000-step stage-1 schedule (same data, seed), each with one part removed; `stageN_<backbone>`: the default model after stage N (an earlier release; its backbone after the underscore: `w16` = resnet10_w16, `s4` = resnet10_w16_s4, `w24_s4` = resnet10_w24_s4); `shipped`: this model; `+zero_meta` rows are a model evaluated with its metadata input set to zero.",
            "",
            "| model | test mono MKPE mm | test stereo MKPE mm | OOD mono MKPE mm | OOD stereo MKPE mm |",
            "| --- | --- | --- | --- | --- |",
        ]
        for name, r in abl.items():
            lines.append(
                f"| {name} | {r['mono']:.2f} | {r['stereo']:.2f} | {r.get('ood_mono', float('nan')):.2f} | {r.get('ood_stereo', float('nan')):.2f} |"
            )
    br = _load(a.breakdown)
    if br:
        lines += [
            "",
            "## Where the error is",
            "",
            "`benchmarks/error_breakdown.py` on the test set: mean keypoint error (mm) after removing more and more of the global pose (wrist; centroid; centroid + best scale; centroid + best rotation; all, = PA-MPJPE), the angle of that rotation, and the spread of predicted / true hand size (true sizes spread about 6 %). Stereo rows other than the head are fusions of the two views' mono predictions done in geometry.",
            "",
            "| head | MKPE | wrist-rel. | centroid-rel. | + scale | + rotation | PA | rotation err. deg (mean) | size ratio mean / SD |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        rows = [("mono", br["mono"])] + [
            (f"stereo: {k.replace('_', ' ')}", v) for k, v in br.get("stereo", {}).items()
        ]
        for name, r in rows:
            lines.append(
                f"| {name} | {r['mkpe_mm']:.2f} | {r['wrist_relative_mm']:.2f} | {r['centroid_relative_mm']:.2f} | {r['centroid_scale_mm']:.2f} | {r['centroid_rotation_mm']:.2f} | {r['pa_mpjpe_mm']:.2f} | {r['rotation_error_deg']['mean']:.1f} | {r['size_ratio']['mean']:.3f} / {r['size_ratio']['sd']:.3f} |"
            )
        if all("distance" in r for _, r in rows):
            lines += [
                "",
                "The distance from the camera, in the (first) camera's frame: the error left with this model's rays and the true distance (the best scale about the camera centre), the spread of log(predicted / true distance), that spread without the mono scale ambiguity (log true / mean hand size added back; what an exact hand size would leave), its correlation with log true size, and the mean angle between predicted and true rays.",
                "",
                "| head | MKPE | MKPE at true distance | log distance ratio SD | SD without hand size | corr. with true size | ray error deg (mean) |",
                "| --- | --- | --- | --- | --- | --- | --- |",
            ]
            for name, r in rows:
                d = r["distance"]
                lines.append(
                    f"| {name} | {r['mkpe_mm']:.2f} | {d['mkpe_true_distance_mm']:.2f} | {d['log_distance_ratio']['sd']:.3f} | {d['log_distance_ratio_sd_without_hand_size']:.3f} | {d['corr_log_distance_ratio_true_size']:.2f} | {d['ray_error_deg']['mean']:.2f} |"
                )
    bb = _load(a.backbones)
    trained = {}
    for item in a.variant_eval:
        name, _, path = item.partition("=")
        trained[name] = _load(Path(path))
    if bb:
        lines += [
            "",
            "## Backbone variants",
            "",
            "MACs, parameters and latency of each registered backbone (random weights, fp32, onnxruntime, 4 crops); test MKPE where a variant was trained (the files named by `--variant-eval`; a variant grown from another continued that one's training, see Training).",
            "",
            "| backbone | GMAC per crop (backbone / network) | parameters (backbone / network incl. mesh decoder) | fp32 4-crop latency p50 ms | test mono / stereo MKPE mm |",
            "| --- | --- | --- | --- | --- |",
        ]
        for name, r in bb.items():
            t = trained.get(name)
            acc = (
                f"{t['mono']['mkpe_mm']:.2f} / {t['stereo']['mkpe_mm']:.2f}" if t else "not trained"
            )
            lines.append(
                f"| {name} | {r['backbone_macs_per_crop'] / 1e9:.4f} / {r['network_macs_per_crop'] / 1e9:.4f} | {r['backbone_parameters']:,} / {r['network_parameters']:,} | {r['fp32_latency_4crops_ms']['p50']:.2f} | {acc} |"
            )
    if exp:
        lines += [
            "",
            "## Export",
            "",
            "```json",
            json.dumps(
                {
                    k: exp[k]
                    for k in exp
                    if k
                    in (
                        "size_bytes",
                        "size_ratio_int8_fp32",
                        "latency_4crops_ms",
                        "latency_ratio_int8_fp32",
                        "mkpe_mm",
                        "mkpe_int8_minus_fp32_mm",
                        "mkpe_int8_vnni_minus_fp32_mm",
                        "machine",
                        "fp32_vs_torch_max_abs_m",
                        "quantization",
                    )
                },
                indent=1,
            ),
            "```",
        ]
    lines += [
        "",
        "## Limits",
        "",
        "- Trained and tested on synthetic data only (our own renderer and procedural hand); no real images.",
        "- A mono crop shows the hand's angular size, not its metric size: mono depth error is bounded below by the scale floor above unless the user's hand size is known.",
        "",
    ]
    a.out.write_text("\n".join(x for x in lines if x is not None))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
