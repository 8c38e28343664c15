#!/usr/bin/env bash
# The GPU benchmark: on one CUDA machine, in under 10 minutes (planned for one H100), with nothing
# installed beyond the README's set-up (.venv from `pip install -e '.[dev,onnx]'`):
#   1. the tests that exercise CUDA paths (fast paths, CUDA-graph replay, mesh stage, live, export);
#   2. renders small synthetic datasets (4 cameras for the quick start, 8 for the paper preset);
#   3. trains the quick-start model and a paper-preset model for a few hundred steps in bf16
#      (loss at the start and the end, steps/s);
#   4. benches the paper preset: 8 / 4 / 2 views, batch 1 and 32, fp32 and bf16, eager, compile and
#      CUDA graphs, forward and forward + mesh (the mesh stage on the GPU, no host synchronisation);
#   and writes everything into one JSON (OUT/gpu_benchmark.json). Each step has a time limit; a step
#   that fails or runs out of time is recorded as such and the script goes on.
#
# usage: benchmarks/gpu.sh [--dry-run] [--out DIR]
#   --dry-run   every step on the CPU with tiny sizes (cpu_tiny standing in for the paper preset, a few
#               steps, CUDA graphs run eagerly on their buffers): checks the script and every code path
#               it calls, in a few minutes, on any machine. No figure of a dry run is a GPU figure.
# Environment: PY (default .venv/bin/python, else python3).
set -uo pipefail
cd "$(dirname "$0")/.."

DRY=0
OUT=gpu_benchmark
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) DRY=1 ;;
    --out) OUT="$2"; shift ;;
    -h|--help) sed -n '2,19p' "$0"; exit 0 ;;
    *) echo "gpu.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
export HF_HUB_OFFLINE=1
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
STEPS="$OUT/steps.jsonl"
: > "$STEPS"
T_START=$(date +%s)

if [ "$DRY" = 1 ]; then
  # compile traces only (backend eager: the path, not inductor's minutes of CPU code generation); the
  # test step runs one test (the suite runs them all)
  DEVICE=cpu; ACCEL=cpu; PAPER=cpu_tiny; VIEWS=2; BATCHES=1,2; DTYPES=fp32,bf16; BACKEND=eager
  ITERS=1; WARMUP=0; MM=256; GRAPHS="--eager-graphs"; STEPS_TRAIN=4; SAMPLES=10; SIZE=96x72; WORKERS=0
  TESTS=(tests/network/test_fast_paths.py -k cpu_bf16_support)
  L_TEST=900; L_RENDER=300; L_TRAIN=600; L_EAGER=600; L_GRAPHS=600; L_COMPILE=900; L_CGRAPHS=900
else
  DEVICE=cuda; ACCEL=gpu; PAPER=paper; VIEWS=8,4,2; BATCHES=1,32; DTYPES=fp32,bf16; BACKEND=inductor
  ITERS=20; WARMUP=5; MM=8192; GRAPHS=""; STEPS_TRAIN=300; SAMPLES=320; SIZE=320x240; WORKERS=4
  TESTS=(tests/network/test_fast_paths.py tests/live tests/export)
  # time limits (s), 570 in all: the whole script stays under 10 minutes even when every step runs out
  L_TEST=60; L_RENDER=30; L_TRAIN=75; L_EAGER=60; L_GRAPHS=40; L_COMPILE=140; L_CGRAPHS=60
  if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "gpu.sh: no CUDA device (torch.cuda.is_available() is False); use --dry-run to check the script" >&2
    exit 2
  fi
fi

# step NAME LIMIT_S CMD...: run CMD with a time limit, log to OUT/NAME.log, record status and seconds
step() {
  local name=$1 limit=$2; shift 2
  local t0 rc
  t0=$(date +%s%N)
  echo "== $name (limit ${limit}s): $*"
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  rc=$?
  local dt
  dt=$(( ($(date +%s%N) - t0) / 1000000 ))
  dt="$((dt / 1000)).$(printf '%03d' $((dt % 1000)))"
  local status=ok
  [ "$rc" = 124 ] && status=timed_out
  [ "$rc" != 0 ] && [ "$rc" != 124 ] && status=failed
  echo "{\"step\": \"$name\", \"status\": \"$status\", \"rc\": $rc, \"seconds\": $dt}" >> "$STEPS"
  echo "   $status in ${dt%.*} s (log: $OUT/$name.log)"
  tail -n 3 "$OUT/$name.log" | sed 's/^/   | /'
  return 0
}

# 1. tests of the CUDA paths (the CPU variants in a dry run)
step tests "$L_TEST" "$PY" -m pytest -q -p no:cacheprovider "${TESTS[@]}"

# 2. data: 4 cameras (quick start) and 8 cameras (paper preset)
step render_quickstart "$L_RENDER" "$PY" -m handmvnet synth --out "$OUT/data4" --rig mvhand --style classic --views 4 \
  --image-size "$SIZE" --samples "$SAMPLES" --workers "$((WORKERS > 0 ? WORKERS : 1))" --quiet
step render_paper "$L_RENDER" "$PY" -m handmvnet synth --out "$OUT/data8" --rig random --views 8 \
  --image-size "$SIZE" --samples "$SAMPLES" --workers "$((WORKERS > 0 ? WORKERS : 1))" --seed 1 --quiet

# 3. training in bf16: the quick start and the paper preset, STEPS_TRAIN steps each
COMMON=(trainer.accelerator=$ACCEL trainer.devices=1 trainer.precision=bf16-mixed trainer.max_steps=$STEPS_TRAIN
        trainer.max_time=null trainer.max_epochs=1000 trainer.val_check_interval=null
        trainer.check_val_every_n_epoch=1000 logging.tensorboard=false logging.picture_every_n_steps=0
        logging.progress_bar=false trainer.log_every_n_steps=5 data.num_workers=$WORKERS data.limit_val_samples=8)
step train_quickstart "$L_TRAIN" "$PY" -m handmvnet train --config configs/quickstart_synth.yaml \
  --out "$OUT/runs_quickstart" --set "${COMMON[@]}" data.root="$OUT/data4"
step train_paper "$L_TRAIN" "$PY" -m handmvnet train --config configs/quickstart_synth.yaml \
  --out "$OUT/runs_paper" --set "${COMMON[@]}" data.root="$OUT/data8" model=$PAPER "model_overrides={}" \
  loss.joints_2d=1.0 optim.lr=1.0e-4 data.batch_size=8

# 4. the network (and forward + mesh) on the paper preset
BENCH=("$PY" -m handmvnet bench --device "$DEVICE" --preset "$PAPER" --iters "$ITERS" --warmup "$WARMUP"
       --matmul-size "$MM" --mesh --keep-going --quiet --compile-backend "$BACKEND")
step bench_eager "$L_EAGER" "${BENCH[@]}" --views "$VIEWS" --batch "$BATCHES" --dtype "$DTYPES" \
  --json "$OUT/bench_eager.json"
step bench_graphs "$L_GRAPHS" "${BENCH[@]}" --views "$VIEWS" --batch 1 --dtype "$DTYPES" --cuda-graphs $GRAPHS \
  --json "$OUT/bench_graphs.json"
# compile: the most views only (each shape compiles anew); the graphs run after it hits the compile cache
FIRST_VIEWS=${VIEWS%%,*}
step bench_compile "$L_COMPILE" "${BENCH[@]}" --views "$FIRST_VIEWS" --batch "$BATCHES" --dtype bf16 --compile \
  --json "$OUT/bench_compile.json"
step bench_compile_graphs "$L_CGRAPHS" "${BENCH[@]}" --views "$FIRST_VIEWS" --batch 1 --dtype bf16 --compile \
  --cuda-graphs $GRAPHS --json "$OUT/bench_compile_graphs.json"

# one JSON of everything
T_END=$(date +%s)
"$PY" - "$OUT" "$DRY" "$((T_END - T_START))" <<'EOF'
import json, sys
from pathlib import Path

from handmvnet import benchmark as B

out, dry, total = Path(sys.argv[1]), sys.argv[2] == "1", float(sys.argv[3])
steps = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines() if line.strip()]
seconds = {s["step"]: s["seconds"] for s in steps}
report = {"dry_run": dry, "note": "a dry run: CPU, tiny sizes; no figure here is a GPU figure" if dry else
          "measured on the CUDA device named in machine", "total_s": total, "steps": steps,
          "machine": B.machine_info("cpu" if dry else "cuda"), "training": {}, "bench": []}
for name in ("quickstart", "paper"):
    try:
        run = sorted((out / f"runs_{name}").iterdir())[-1]
        report["training"][name] = B.summarise_training(run, seconds.get(f"train_{name}"))
    except Exception as e:  # noqa: BLE001 - recorded
        report["training"][name] = {"error": f"{type(e).__name__}: {e}"}
for f in sorted(out.glob("bench_*.json")):
    report["bench"] += [{**r, "run": f.stem} for r in json.loads(f.read_text())["results"]]
(out / "gpu_benchmark.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
ok = sum(s["status"] == "ok" for s in steps)
print(f"gpu.sh: {ok}/{len(steps)} steps ok in {total:.0f} s; wrote {out / 'gpu_benchmark.json'}")
for name, t in report["training"].items():
    if "error" not in t:
        print(f"  train {name}: loss {t['loss_first']:.3f} -> {t['loss_last']:.3f} over {t['steps']} steps"
              + (f", {t['steps_per_s']:.2f} steps/s (wall, with start-up)" if "steps_per_s" in t else ""))
print(B.format_table(report["bench"]))
sys.exit(0 if ok == len(steps) else 1)
EOF
