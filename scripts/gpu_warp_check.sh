#!/usr/bin/env bash
# MJX's Warp implementation on the GPU machine, after `scripts/gpu_warp.sh` installed it. Jobs, in the
# order given (default: all, which is more than one 600 s device call holds):
#   tasks    the expert's single-task table (the demonstrations issue's 50 episodes per task and scene)
#   chained  the same for the seven tasks that need a prefix (bench/expert_chained_tasks.py)
#   budget   the paper's fine-tuning budget (1000 episodes, random policy), end to end with compile
#   eval     1000 CALVIN chains with a random network policy, end to end with compile
#   physics  physics throughput Warp vs JAX vs native MuJoCo (host cores) at 16384 envs
#   chains   the expert in CALVIN's 1000 chains in D
# Each job has a timeout (T_<job> seconds). Writes JSON and logs into $OUT, and Warp's kernel cache
# (compiled on first use) as $OUT/warpcache.tgz.part* so that a later session can carry it.
set -u
export PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=${RFTF_JAX_CACHE:-/tmp/xla} WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warpcache}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
if ls carry/warpcache.tgz.part* >/dev/null 2>&1 && [ ! -d "$WARP_CACHE_PATH" ]; then
  mkdir -p "$WARP_CACHE_PATH" && cat carry/warpcache.tgz.part* | tar xzf - -C "$WARP_CACHE_PATH"
fi
impl=warp
python -c "import warp" 2>/dev/null || { echo "no warp: JAX implementation instead"; impl=jax; }
run() {  # name timeout args...
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS
  timeout "$limit" python "$@" >"$OUT/$name.log" 2>&1
  echo "== $name: exit $? after $((SECONDS - t0)) s"; tr '\r' '\n' <"$OUT/$name.log" | grep -v '^\s*steps ' | tail -n 40
}
[ $# -eq 0 ] && set -- tasks chained budget eval physics chains
for job in "$@"; do
  case $job in
    tasks) run expert_tasks_$impl "${T_tasks:-260}" bench/expert_tasks.py --impl $impl --episodes 50 --out "$OUT/expert_tasks_$impl.json" ;;
    chained) run expert_chained_tasks_$impl "${T_chained:-160}" bench/expert_chained_tasks.py --impl $impl --episodes 50 --out "$OUT/expert_chained_tasks_$impl.json" ;;
    budget) run finetune_budget_$impl "${T_budget:-200}" bench/finetune_budget.py --impl $impl --out "$OUT/finetune_budget_$impl.json" ;;
    eval) run eval_1000_$impl "${T_eval:-150}" bench/eval_chains.py --impl $impl --num-sequences 1000 --out "$OUT/eval_1000_$impl.json" ;;
    physics) run physics "${T_physics:-150}" bench/physics.py --impl $impl jax --batch 16384 --steps 100 --reps 2 --out "$OUT/physics.json" ;;
    chains) run expert_chains_$impl "${T_chains:-150}" bench/expert_chains.py --impl $impl --num-sequences 1000 --out "$OUT/expert_chains_$impl.json" ;;
    *) echo "unknown job $job" ;;
  esac
done
[ -d "$WARP_CACHE_PATH" ] && tar czf - -C "$WARP_CACHE_PATH" . | split -b 15m - "$OUT/warpcache.tgz.part" && du -sh "$WARP_CACHE_PATH"
ls -la "$OUT"
