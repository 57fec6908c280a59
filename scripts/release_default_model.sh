#!/usr/bin/env bash
# Turn a training run into the shipped default model and every measured figure about it:
# slim checkpoint, eval (test, OOD rig, and the first TRAIN_EVAL_FRAMES training frames for the
# generalisation gap), error breakdown, ablation rows, ONNX fp32/int8
# export (both int8 builds) with its report, int8 variant table, 4-crop runtime bench, model card, demo picture.
#
#   RUN=runs/stage8 STAGE=8 CKPT=runs/stage8/last.pt TRAIN=/work/data/train_s78 \
#       TEST=/work/data/test_s999 OOD=/work/data/ood_s777 \
#       PREVIOUS=stage7_s4 PREVIOUS_DESCRIPTION="stage-7 default model (resnet10_w16_s4, commit 8e853bb)" \
#       VARIANT_EVALS="resnet10_w16=benchmarks/results/eval_test_resnet10_w16.json" \
#       KEYPOINTS_PARAM_WEIGHT=0.75 scripts/release_default_model.sh
#
# KEYPOINTS_PARAM_WEIGHT (unset: the checkpoint's own, which a stage inherits from its --init)
# is the shipped network's blend of its keypoint head and hand layer
# (NetworkConfig.keypoints_param_weight), the best_keypoints_param_weight of
# benchmarks/ray_fusion_scale.py on a fresh validation set.
#
# The run's train_summary.json is kept as benchmarks/results/stages/stage$STAGE.json and TRAIN's
# card as benchmarks/results/data_cards/<TRAIN folder name>.json; the model card lists every kept
# stage and data set, so a release needs no run folder of an earlier machine. PREVIOUS (optional)
# keeps the replaced model's figures under that name (benchmarks/keep_previous_release.py).
# The shipped network's own test eval is added to the backbone table under its backbone name.
# The figures in benchmarks/results/ are on the sets made by
#   direg3d-synth --out /work/data/test_s999 --frames 1500 --seed 999 --frames-per-shard 250
#   direg3d-synth --out /work/data/ood_s777 --frames 500 --seed 777 --frames-per-shard 250 \
#       --rig direg3d/assets/rig_ood_800x600.json
# (the random stream depends on the shard size: another --frames-per-shard makes other hands).
set -euo pipefail
: "${RUN:?training run directory}" "${TRAIN:?training data set}" "${TEST:?test data set}"
: "${OOD:?out-of-distribution rig data set}" "${STAGE:?number of this training stage}"
CKPT=${CKPT:-$RUN/best.pt}
SHIPPED=${SHIPPED:-the best checkpoint of the last stage by validation mono MKPE}
BIN=${BIN:-.venv/bin}
R=benchmarks/results
A=direg3d/assets
mkdir -p out "$R/stages" "$R/data_cards"
if [ -n "${PREVIOUS:-}" ]; then
    "$BIN/python" benchmarks/keep_previous_release.py --name "$PREVIOUS" \
        --description "${PREVIOUS_DESCRIPTION:?how to describe the replaced model}"
fi
cp "$RUN/train_summary.json" "$R/stages/stage$STAGE.json"
cp "$TRAIN/card.json" "$R/data_cards/$(basename "$TRAIN").json"

"$BIN/python" -c "
from direg3d.train.checkpoint import slim_checkpoint
slim_checkpoint('$CKPT', '$A/direg3d_default.pt', {'note': 'direg3d default model, see MODEL_CARD.md'},
                network={'keypoints_param_weight': float('${KEYPOINTS_PARAM_WEIGHT:-}')} if '${KEYPOINTS_PARAM_WEIGHT:-}' else None)
"
cp "$RUN/loss_curves.png" docs/images/loss_curves.png

"$BIN/direg3d-eval" --model "$A/direg3d_default.pt" --data "$TEST" --out "$R/eval_test" | tee "$R/eval_test.log"
cp "$R/eval_test/eval.json" "$R/eval_test.json"
cp "$R/eval_test/pck.png" docs/images/pck_test.png
"$BIN/direg3d-eval" --model "$A/direg3d_default.pt" --data "$OOD" --out "$R/eval_ood" | tee "$R/eval_ood.log"
cp "$R/eval_ood/eval.json" "$R/eval_ood.json"
"$BIN/direg3d-eval" --model "$A/direg3d_default.pt" --data "$TRAIN" --first-frames "${TRAIN_EVAL_FRAMES:-2000}" \
    --out "$R/eval_train_frames" > "$R/eval_train_frames.log"
cp "$R/eval_train_frames/eval.json" "$R/eval_train_frames.json"
"$BIN/python" benchmarks/error_breakdown.py --model "$A/direg3d_default.pt" --data "$TEST" \
    --json "$R/error_breakdown.json" > out/error_breakdown.log

"$BIN/python" benchmarks/ablations.py --test "$TEST" --ood "$OOD" --json "$R/ablations.json" --update \
    --run "shipped=$A/direg3d_default.pt" --run "shipped+zero_meta=$A/direg3d_default.pt"

"$BIN/direg3d-export" --int8 --vnni-variant --fixed --checkpoint "$A/direg3d_default.pt" \
    --calibration "$TRAIN" --test-data "$TEST" --out out/export > out/export.log
cp out/export/direg3d_fp32.onnx out/export/direg3d_fp32_fixed.onnx out/export/direg3d_int8.onnx \
    out/export/direg3d_int8_vnni.onnx "$A/"
cp out/export/export_report.json "$R/export_report.json"

# both int8 builds on the whole test set; the VNNI build's figure is only meaningful where this
# host has VNNI (its eval JSON records the machine)
for build in int8 int8_vnni; do
    "$BIN/direg3d-eval" --model "$A/direg3d_$build.onnx" --data "$TEST" --out "$R/eval_test_$build" \
        > "$R/eval_test_$build.log"
    cp "$R/eval_test_$build/eval.json" "$R/eval_test_$build.json"
done

"$BIN/python" benchmarks/int8_variants.py --checkpoint "$A/direg3d_default.pt" \
    --calibration "$TRAIN" --test-data "$TEST" --json "$R/int8_variants.json" > out/int8_variants.log

"$BIN/python" benchmarks/backbone_variants.py --json "$R/backbone_variants.json"

"$BIN/direg3d-bench" --crops 4 --frames 500 --json "$R/bench_4crops.json" --png "$R/latency_hist.png"

train_args=()
while read -r s; do train_args+=(--train "$s"); done < <(ls "$R"/stages/stage*.json | sort -V)
for c in "$R"/data_cards/*.json; do train_args+=(--data-card "$c"); done
shipped_backbone=$("$BIN/python" -c "
import torch
print(torch.load('$A/direg3d_default.pt', map_location='cpu', weights_only=True)['network']['backbone'])
")
train_args+=(--variant-eval "$shipped_backbone=$R/eval_test.json")
for v in ${VARIANT_EVALS:-}; do train_args+=(--variant-eval "$v"); done
"$BIN/python" benchmarks/model_card.py "${train_args[@]}" --shipped "$SHIPPED" \
    --eval "$R/eval_test.json" --ood "$R/eval_ood.json" --export "$R/export_report.json" \
    --ablations "$R/ablations.json" --test-card "$TEST/card.json" --ood-card "$OOD/card.json" \
    --backbones "$R/backbone_variants.json" --breakdown "$R/error_breakdown.json" \
    --train-eval "$R/eval_train_frames.json" --eval-int8 "$R/eval_test_int8.json" \
    --eval-int8-vnni "$R/eval_test_int8_vnni.json"
"$BIN/direg3d-demo" --out out/demo
cp out/demo/demo.png docs/images/demo.png
