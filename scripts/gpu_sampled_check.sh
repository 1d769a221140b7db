#!/usr/bin/env bash
# Single-task success in D (evaluation phrasings, 20 episodes a task, the pipeline's setups) with
# *sampled* actions (the pipeline's tasks-* steps act greedily), for each NAME:CHECKPOINT given:
#   bash scripts/gpu_sampled_check.sh base:carry/results/paper/bc abc-dense:carry/results/paper/ppo/ABC-dense
# With PPO_D=1 it first fine-tunes in D as the paper preset's ppo-D-dense / ppo-D-sparse steps do
# (same config and seed, from carry/results/paper/{bc,value}) into runs/ppo-D-{dense,sparse}, which
# can then be named. On the GPU machine ($OUT set); each result lands in $OUT as it ends, so a call
# cut short keeps what finished.
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=${RFTF_JAX_CACHE:-/tmp/xla}
R=carry/results/paper
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
if [ "${PPO_D:-0}" = 1 ]; then
  for reward in dense sparse; do
    python train.py --stage ppo --env D --preset paper --episodes 1000 --reward "$reward" \
      --init $R/bc --value $R/value --out runs/ppo-D-$reward 2>&1 | tr '\r' '\n' | grep -v '^$' >"$OUT/ppo-D-$reward.log"
    tail -n 5 "$OUT/ppo-D-$reward.log"; cp runs/ppo-D-$reward.metrics.jsonl "$OUT/" 2>/dev/null
  done
fi
for pol in "$@"; do
  name=${pol%%:*}; ckpt=${pol#*:}
  python bench/task_eval.py --checkpoint "$ckpt" --env D --episodes 20 --split eval --sample \
    --out "$OUT/tasks_sampled_$name.json" 2>&1 | tr '\r' '\n' | grep -v '^$' | tail -n 2
done
