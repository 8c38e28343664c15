#!/usr/bin/env bash
# Synthetic quick start: render a multi-view hand dataset, train a small CPU model for ~15 minutes,
# evaluate it on the held-out test split (with the DLT baseline of the model's own 2D joints).
#
#   scripts/quickstart.sh [DATA_DIR] [RUNS_DIR]          (defaults: data/synth_quickstart, runs)
# Environment: SAMPLES (3000), WORKERS (2), PY (python of the environment with handmvnet installed),
#              EXTRA (more 'key=value' overrides for training, e.g. "trainer.max_time=00:00:05:00").
set -euo pipefail
DATA=${1:-data/synth_quickstart}
RUNS=${2:-runs}
SAMPLES=${SAMPLES:-3000}
WORKERS=${WORKERS:-2}
PY=${PY:-python}
CONFIG=$("$PY" -c "import importlib.resources as r; print(r.files('handmvnet') / 'configs' / 'quickstart_synth.yaml')")

echo "== 1/3 synthetic data: $SAMPLES samples, mvhand rig (4 cameras), 320x240 -> $DATA"
start=$(date +%s)
"$PY" -m handmvnet synth --out "$DATA" --rig mvhand --style classic --image-size 320x240 --samples "$SAMPLES" \
    --workers "$WORKERS" --seed 0
echo "   data: $(( $(date +%s) - start )) s"

echo "== 2/3 training ($CONFIG)"
start=$(date +%s)
out=$(mktemp)
# shellcheck disable=SC2086
"$PY" -m handmvnet train --config "$CONFIG" --out "$RUNS" --set data.root="$DATA" ${EXTRA:-} | tee "$out"
RUN=$(sed -n 's/^run folder: //p' "$out" | tail -1)
rm -f "$out"
echo "   training: $(( $(date +%s) - start )) s, run folder $RUN"

echo "== 3/3 evaluation on the test split"
CKPT="$RUN/checkpoints/best.ckpt"
[ -f "$CKPT" ] || CKPT="$RUN/checkpoints/last.ckpt"
"$PY" -m handmvnet eval --checkpoint "$CKPT" --data "$DATA" --split test \
    --json "$RUN/eval_test.json" --predictions "$RUN/pred_test.npz" --gt-out "$RUN/gt_test.npz"
