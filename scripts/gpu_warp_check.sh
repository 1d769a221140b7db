#!/usr/bin/env bash
# MJX's Warp implementation on the GPU machine, after `scripts/gpu_warp.sh` installed it: the expert's
# single-task table (the demonstrations issue's 50 episodes per task and scene), the expert in 1000
# CALVIN chains, and physics throughput Warp vs JAX. Writes JSON and logs into $OUT.
set -u
export PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=${RFTF_JAX_CACHE:-/tmp/xla}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
impl=warp
python -c "import warp" 2>/dev/null || { echo "no warp: JAX implementation instead"; impl=jax; }
run() {  # name timeout args...
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS
  timeout "$limit" python "$@" >"$OUT/$name.log" 2>&1
  echo "== $name: exit $? after $((SECONDS - t0)) s"; grep -v '^\s*steps ' "$OUT/$name.log" | tail -n 45
}
run expert_tasks_$impl "${T1:-260}" bench/expert_tasks.py --impl $impl --episodes 50 --out "$OUT/expert_tasks_$impl.json"
run expert_chains_$impl "${T2:-150}" bench/expert_chains.py --impl $impl --num-sequences 1000 --out "$OUT/expert_chains_$impl.json"
run physics "${T3:-120}" bench/physics.py --impl $impl jax --batch 4096 --steps 100 --reps 2 --no-native --out "$OUT/physics.json"
