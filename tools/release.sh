#!/usr/bin/env bash
# Turn a training run into the shipped default model and the release's measured figures, once:
# slim checkpoint, test-set eval, ONNX fp32/int8 export (both int8 builds, the fixed variant),
# the int8 builds' evals, the camera-mounting benchmark, the 4-crop bench, the demo picture and
# the model card. benchmarks/results/ then holds this release's figures only.
#
#   RUN=runs/w1 TRAIN=/work/data/train_w2 TEST=/work/data/test_w2_s999 \
#       RECIPE=recipes/finetune_w2.json INIT_NAME=previous_release.pt \
#       INIT_NOTE="the previous release's weights" tools/release.sh
#
# KEYPOINTS_PARAM_WEIGHT (unset: the checkpoint's own) sets the reported keypoints' blend of the
# keypoint head and the hand layer (NetworkConfig.keypoints_param_weight) without retraining.
# CKPT (unset: $RUN/last.pt) ships another of the run's checkpoints, e.g. $RUN/average_last.pt
# (the weight average of a run with ema_decay; the model card says which shipped).
# The test set is `direg3d-synth --out TEST --frames 1500 --seed 999 --frames-per-shard 250`.
set -euo pipefail
: "${RUN:?training run directory}" "${TRAIN:?training data set}" "${TEST:?test data set}"
CKPT=${CKPT:-$RUN/last.pt}
BIN=${BIN:-.venv/bin}
R=benchmarks/results
A=direg3d/assets
mkdir -p out "$R" docs/images

"$BIN/python" -c "
from direg3d.train.checkpoint import slim_checkpoint
w = '${KEYPOINTS_PARAM_WEIGHT:-}'
slim_checkpoint('$CKPT', '$A/direg3d_default.pt', {'note': 'direg3d default model, see MODEL_CARD.md'},
                network={'keypoints_param_weight': float(w)} if w else None)
"
cp "$RUN/train_summary.json" "$R/train_summary.json"
cp "$TRAIN/card.json" "$R/data_card_train.json"
cp "$TEST/card.json" "$R/data_card_test.json"
cp "$RUN/loss_curves.png" docs/images/loss_curves.png

"$BIN/direg3d-eval" --model "$A/direg3d_default.pt" --data "$TEST" --out out/eval_test > out/eval_test.log
cp out/eval_test/eval.json "$R/eval_test.json"
cp out/eval_test/pck.png docs/images/pck_test.png

"$BIN/direg3d-export" --int8 --vnni-variant --fixed --checkpoint "$A/direg3d_default.pt" \
    --calibration "$TRAIN" --test-data "$TEST" --out out/export > out/export.log
cp out/export/direg3d_fp32.onnx out/export/direg3d_fp32_fixed.onnx out/export/direg3d_int8.onnx \
    out/export/direg3d_int8_vnni.onnx "$A/"
cp out/export/export_report.json "$R/export_report.json"
for build in int8 int8_vnni; do
    "$BIN/direg3d-eval" --model "$A/direg3d_$build.onnx" --data "$TEST" --out "out/eval_$build" \
        > "out/eval_$build.log"
    cp "out/eval_$build/eval.json" "$R/eval_test_$build.json"
done

"$BIN/python" benchmarks/roll_invariance.py --model "$A/direg3d_default.pt" --frames 600 \
    --keep "${ROLL_DATA:-out/roll}" --json "$R/roll_invariance.json" > out/roll.log
"$BIN/direg3d-bench" --crops 4 --frames 500 --json "$R/bench_4crops.json" --png "$R/latency_hist.png"
"$BIN/direg3d-demo" --out out/demo
cp out/demo/demo.png docs/images/demo.png

# what the model card says of this release beyond its figures, for tools/release_detector.sh
# (which writes the whole card again with the detector's section)
"$BIN/python" -c "
import json, sys
json.dump(dict(zip(('recipe', 'init_name', 'init_note', 'weights'), sys.argv[1:])),
          open('$R/hand_release.json', 'w'), indent=1)" "${RECIPE:-}" "${INIT_NAME:-}" "${INIT_NOTE:-}" \
    "$([ "$(basename "$CKPT")" = average_last.pt ] && echo average || echo last)"

"$BIN/python" tools/model_card.py --summary "$R/train_summary.json" \
    --data-card "$R/data_card_train.json" --test-card "$R/data_card_test.json" \
    --eval "$R/eval_test.json" --eval-int8 "$R/eval_test_int8.json" \
    --eval-int8-vnni "$R/eval_test_int8_vnni.json" --roll "$R/roll_invariance.json" \
    --bench "$R/bench_4crops.json" --hand-release "$R/hand_release.json"
