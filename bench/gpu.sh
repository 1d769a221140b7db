#!/usr/bin/env bash
# Every benchmark on one GPU, in one command: about 5-6 minutes on an H100 (hard cap ~8.5 min).
#
#   bash bench/gpu.sh            # in the repo root; writes everything under "$OUT/bench/" (./runs/bench/
#                                # without $OUT)
#
# What it runs (bench/suite.py --preset gpu; see docs/benchmarks.md):
#   1. the fine-tuning budget (1000 episodes = 1 iteration of 1000 envs x 360 steps) and the 1000-chain
#      evaluation (360 steps a subtask), each end to end from process start, compile included;
#   2. physics / env / rollout / value / full iteration at 4096 envs x 100 steps (the >= 0.75 ratio),
#      the sweep of physics and iteration over 1024, 4096, 16384, 32768 envs at 25 steps, one traced
#      iteration (profile);
#   3. the scaling plot (scaling.png with matplotlib, else scaling.svg).
# Files: finetune_budget.json, eval_1000.json, pipeline.json, suite.json, profile_iteration.tar.gz,
# scaling.png|svg, gpu.log. Extra arguments go to suite.py (e.g. --checkpoint DIR, --skip end2end).
# BENCH_DEADLINE (default 400 s from the start): jobs not started by then are skipped, and a running
# one is killed 90 s later, so the command ends well inside 10 minutes.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT_DIR="${OUT:-runs}/bench"
mkdir -p "$OUT_DIR"
export RFTF_MJX_IMPL="${RFTF_MJX_IMPL:-jax}" PYTHONUNBUFFERED=1
PY="${PYTHON:-python}"
{
  echo "== $(date -u +%FT%TZ) $(git rev-parse --short HEAD 2>/dev/null) RFTF_MJX_IMPL=$RFTF_MJX_IMPL"
  nvidia-smi --query-gpu=name,memory.total,memory.used,driver_version --format=csv 2>&1 || true
} 2>&1 | tee "$OUT_DIR/gpu.log"
# Fail fast where JAX has no GPU (the GPU sizes would take far too long on a CPU).
"$PY" -c "import jax, sys; print('jax', jax.__version__, jax.devices()); sys.exit(jax.default_backend() != 'gpu')" \
  2>&1 | tail -1 | tee -a "$OUT_DIR/gpu.log"
if [ "${PIPESTATUS[0]}" != 0 ] && [ "${BENCH_ALLOW_CPU:-0}" != 1 ]; then
  echo "no GPU backend in JAX: stopping (BENCH_ALLOW_CPU=1 to run anyway)" | tee -a "$OUT_DIR/gpu.log"
  exit 1
fi
"$PY" bench/suite.py --preset gpu --out-dir "$OUT_DIR" --deadline "${BENCH_DEADLINE:-400}" --grace 90 "$@" \
  2>&1 | tee -a "$OUT_DIR/gpu.log"
rc=${PIPESTATUS[0]}
if [ -f "$OUT_DIR/pipeline.json" ]; then
  "$PY" bench/plot.py "$OUT_DIR/pipeline.json" --out "$OUT_DIR/scaling.png" 2>&1 | tee -a "$OUT_DIR/gpu.log"
fi
exit "$rc"
