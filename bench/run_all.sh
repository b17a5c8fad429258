#!/usr/bin/env bash
# Run every benchmark once, one after another (each measures its own ratios in one run), and
# keep the output: the numbers in docs/benchmarks.md come from this log.
#   DEMOS=path/to/demos bash bench/run_all.sh [LOG]   (~15 min on 2 cores; nothing else running)
# DEMOS (optional): a `pvi-pipeline demos` dataset for real bytes per episode; with LEROBOT_PYTHON
# (a python that has `lerobot`, e.g. a separate venv) it is also loaded with LeRobotDataset.
set -uo pipefail
cd "$(dirname "$0")/.."
log="${1:-bench_results.log}"
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
: > "$log"
run() {
  echo "=== $* ($(date -u +%H:%M:%S))" | tee -a "$log"
  "$@" 2>&1 | grep -v -E "EGLError|Exception ignored|^Traceback|^  File|glCheckError" | tee -a "$log"
}
run python bench/bench_sim.py --task transfer_cube --steps 50 --sizes 96x128 224x224 240x320
run python bench/bench_experts.py --seeds 10 --no-write
run python bench/bench_dataset.py --image-size 96x128
[ -n "${DEMOS:-}" ] && run python bench/bench_dataset.py --dataset "$DEMOS"
run python bench/bench_encoders.py --height 96 --width 128 --batch 8 --repeats 5
run python bench/bench_extract.py --episodes 3 --length 60 --frames 8
run python bench/bench_extract.py --episodes 12 --length 60 --frames 8
run python bench/bench_extract.py --episodes 6 --length 300 --frames 8
run python bench/bench_loader.py
run python bench/bench_models.py
run python bench/bench_train.py
run python bench/bench_eval.py
run python bench/bench_serve.py
run python bench/bench_faults.py --kills 3
[ -n "${DEMOS:-}" ] && [ -n "${LEROBOT_PYTHON:-}" ] && run "$LEROBOT_PYTHON" bench/bench_lerobot_compat.py "$DEMOS"
echo "log: $log"
