#!/usr/bin/env bash
# Turn a detector training run into the shipped hand detector and its measured figures, once:
# the checkpoint, the ONNX fp32/int8 builds with their export report, the test-set figures
# (direg3d-eval --detector, and its picture), the bench with and without the detector on this
# machine, the demo with the detector and with simulated boxes, and the model card.
#
#   RUN=runs/det4 CALIB=/work/data/det_train_a VAL=/work/data/det_val_all \
#       TEST=/work/data/det_test_all tools/release_detector.sh
#
# VAL: a held-out set (another fresh seed, with empty frames) the threshold is chosen on.
# DETECTOR_INIT_NOTE: where the run's --init weights came from (the model card says it).
# TEST: a fresh set made with `direg3d-synth --detector-frames` (frames with hands of a seed
# never trained on, merged with empty frames: `--hands-p 1,0,0`).
#
#   VAL=/work/data/det_val_all TEST=/work/data/det_test_all KEEP_DETECTOR=1 tools/release_detector.sh
#
# after a release of the hand model alone: the shipped detector, its ONNX builds and its own
# figures (export report, test set, Quest-3-like rig) stay as committed, and what depends on the
# hand model (the side check's weights and the figures with them, both benches, the three
# demos) and the model card are made again.
#
#   VERIFIER_RUN=runs/ver1 VERIFIER_CALIB=/work/data/ver_train VAL=... TEST=... \
#       [KEEP_DETECTOR=1] tools/release_detector.sh
#
# also releases the hand verifier: its export with the options and threshold chosen on VAL,
# and the test-set figures with it and without it (VAL and TEST then made with --store-frames).
#
#   SIDE_CHECK=1 VAL=... TEST=... KEEP_DETECTOR=1 tools/release_detector.sh
#
# refits the side check's weights on VAL (tools/fit_side_check.py; done too whenever the
# detector or the verifier is released, and after a hand model release, whose int8 build the
# shipped weights do not name) and measures everything that depends on them again: VAL and
# TEST are then needed with KEEP_DETECTOR=1 too.
set -euo pipefail
BIN=${BIN:-.venv/bin}
SEQ=${SEQ:-10}
R=benchmarks/results
A=direg3d/assets
mkdir -p out "$R" docs/images

# "FLAG FILE" where FILE exists (a release before the verifier has none of its files)
if_file() { if [ -f "$2" ]; then echo "$1 $2"; fi; }

# the data sets of a training run, as their cards (a run made elsewhere brings its own file)
data_cards() {  # RUN_DIR NAME OUT_JSON
    if [ -f "$1/$2" ]; then
        cp "$1/$2" "$3"
    else
        "$BIN/python" - "$1/summary.json" "$3" <<'PY'
import json, sys
from pathlib import Path
cfg = json.loads(Path(sys.argv[1]).read_text())["config"]
cards = [json.loads((Path(p) / "card.json").read_text()) | {"path": p} for p in cfg["data"]]
Path(sys.argv[2]).write_text(json.dumps(cards, indent=1))
PY
    fi
}

if [ -z "${KEEP_DETECTOR:-}" ]; then
    : "${RUN:?detector training run}" "${CALIB:?calibration data set}" "${TEST:?test data set}"
    : "${VAL:?held-out data set for the threshold}"
    cp "$RUN/detector.pt" "$A/detector_default.pt"
    cp "$RUN/summary.json" "$R/detector_train_summary.json"
    data_cards "$RUN" detector_data_cards.json "$R/detector_data_cards.json"
    "$BIN/direg3d-export" --detector "$A/detector_default.pt" --int8 --calibration "$CALIB" \
        --threshold-data "$VAL" --test-data "$TEST" --out out/export_detector > out/export_detector.log
    cp out/export_detector/detector_fp32.onnx out/export_detector/detector_int8.onnx "$A/"
    cp out/export_detector/detector_export_report.json "$R/detector_export_report.json"
fi

if [ -n "${VERIFIER_RUN:-}" ]; then
    : "${VERIFIER_CALIB:?verifier patch data set (direg3d-synth --verifier-patches)}"
    : "${VAL:?held-out data set (--store-frames --detector-frames) for its options and threshold}"
    : "${TEST:?test data set (--store-frames --detector-frames)}"
    cp "$VERIFIER_RUN/verifier.pt" "$A/verifier_default.pt"
    cp "$VERIFIER_RUN/summary.json" "$R/verifier_train_summary.json"
    data_cards "$VERIFIER_RUN" verifier_data_cards.json "$R/verifier_data_cards.json"
    "$BIN/direg3d-export" --verifier "$A/verifier_default.pt" --int8 \
        --calibration "$VERIFIER_CALIB" --threshold-data "$VAL" --out out/export_verifier \
        > out/export_verifier.log
    cp out/export_verifier/verifier_fp32.onnx out/export_verifier/verifier_int8.onnx "$A/"
    cp out/export_verifier/verifier_export_report.json "$R/verifier_export_report.json"
fi

# the side check's weights are the hand model's too: stale after a hand model release
STALE_SIDE_CHECK=$("$BIN/python" -c "
from direg3d.assets import DEFAULT_INT8, shipped_side_check
from direg3d.runtime.side_check import SideCheckWeights, file_sha256
p = shipped_side_check()
print('' if p is None or file_sha256(DEFAULT_INT8) in SideCheckWeights.load(p).models else 1)")
if [ -z "${KEEP_DETECTOR:-}" ] || [ -n "${VERIFIER_RUN:-}" ] || [ -n "${SIDE_CHECK:-}" ] \
    || [ -n "$STALE_SIDE_CHECK" ]; then
    # the side check's weights, fitted on the held-out set for this detector and verifier
    : "${VAL:?held-out data set (--store-frames --detector-frames) for the side check}"
    "$BIN/python" tools/fit_side_check.py --data "$VAL" --weights "$A/side_check.json" \
        --json "$R/side_check_fit.json" > out/fit_side_check.log
    # the test set decoded as the runtime decodes (with the shipped verifier where one ships and
    # the set has its raw frames), and the detector without the verifier beside it
    "$BIN/direg3d-eval" --model "$A/direg3d_int8.onnx" --data "$TEST" --detector \
        --out out/eval_detector > out/eval_detector.log
    "$BIN/direg3d-eval" --model "$A/direg3d_int8.onnx" --data "$TEST" --detector --verifier none \
        --side-check none --out out/eval_detector_alone > out/eval_detector_alone.log
    "$BIN/python" -c "
import json
for src, dst in (('eval_detector', 'eval_detector'), ('eval_detector_alone', 'eval_detector_alone')):
    r = json.load(open(f'out/{src}/eval.json'))
    json.dump(r['detector'], open(f'$R/{dst}.json', 'w'), indent=1)"
    cp out/eval_detector/detections.png docs/images/detections.png

    # the same through a real Quest-3-like rig (1280x1024, cameras rolled 90 degrees)
    "$BIN/direg3d-synth" --out out/det_quest --frames 400 --seed 2597 --detector-frames \
        --store-frames --rig tests/fixtures/quest3-like-rig-1280x1024.json > /dev/null
    "$BIN/python" -c "
import json
from pathlib import Path
from direg3d.assets import shipped_detector, shipped_verifier
from direg3d.detector.evaluate import evaluate_detector
from direg3d.detector.verify import HandVerifier
from direg3d.synth.dataset import SynthDataset
from direg3d.train.evaluate import load_side_check
data = SynthDataset('out/det_quest')
v = shipped_verifier()
r = evaluate_detector(shipped_detector(), data, verifier=None if v is None else HandVerifier(v),
                      side_check=load_side_check('shipped', Path('$A/direg3d_int8.onnx'), data))
json.dump(r, open('$R/eval_detector_quest.json', 'w'), indent=1)"
fi

# both benches on this machine, one after the other: the figure without the detector is the
# comparison for the one with it
"$BIN/direg3d-bench" --crops 4 --frames 1000 --model int8 --no-torch \
    --json "$R/bench_4crops_this_machine.json" > /dev/null
"$BIN/direg3d-bench" --crops 4 --frames 1000 --model int8 --no-torch --detector \
    --json "$R/bench_4crops_detector.json" > /dev/null

"$BIN/direg3d-demo" --sequences "$SEQ" --out out/demo --json out/demo_detector.json > /dev/null
cp out/demo/demo.png docs/images/demo.png
"$BIN/direg3d-demo" --sequences "$SEQ" --no-detector-stereo --out out/demo_alone \
    --json out/demo_detector_each_camera_alone.json > /dev/null
"$BIN/direg3d-demo" --sequences "$SEQ" --boxes simulated --out out/demo_simulated \
    --json out/demo_simulated.json > /dev/null
"$BIN/python" -c "
import json
names = ('detector', 'detector_each_camera_alone', 'simulated')
out = {k: json.load(open(f'out/demo_{k}.json')) for k in names}
json.dump(out, open('$R/demo_detector_vs_simulated.json', 'w'), indent=1)"

"$BIN/python" tools/model_card.py --summary "$R/train_summary.json" \
    --data-card "$R/data_card_train.json" --test-card "$R/data_card_test.json" \
    --eval "$R/eval_test.json" --eval-int8 "$R/eval_test_int8.json" \
    --eval-int8-vnni "$R/eval_test_int8_vnni.json" --roll "$R/roll_invariance.json" \
    --bench "$R/bench_4crops.json" --hand-release "$R/hand_release.json" \
    --detector-summary "$R/detector_train_summary.json" \
    --detector-export "$R/detector_export_report.json" --detector-eval "$R/eval_detector.json" \
    --detector-bench "$R/bench_4crops_detector.json" --detector-quest "$R/eval_detector_quest.json" \
    --detector-bench-without "$R/bench_4crops_this_machine.json" \
    --detector-demo "$R/demo_detector_vs_simulated.json" \
    --detector-data-cards "$R/detector_data_cards.json" \
    $(if_file --detector-eval-alone "$R/eval_detector_alone.json") \
    $(if_file --verifier-summary "$R/verifier_train_summary.json") \
    $(if_file --verifier-export "$R/verifier_export_report.json") \
    $(if_file --verifier-data-cards "$R/verifier_data_cards.json") \
    --detector-init-note "${DETECTOR_INIT_NOTE:-}"
