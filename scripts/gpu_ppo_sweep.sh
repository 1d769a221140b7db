#!/usr/bin/env bash
# bench/ppo_sweep.py on the GPU machine ($OUT set), from the paper run's base policy and value model:
#   RUNS="dense:3e-4 sparse:3e-4 dense:1e-4" KEEP="dense-lr0.0003 sparse-lr0.0003" bash scripts/gpu_ppo_sweep.sh
# reads results/paper/{bc,value} (left by scripts/gpu_paper.sh on a warm machine, else restored from
# carry/paper_state.tar.part*, as scripts/paper_carry.sh builds it). Results land in $OUT as they end
# (sweep.jsonl, the runs' metrics); KEEP names runs whose last checkpoint comes back too.
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=${RFTF_JAX_CACHE:-/tmp/xla}
R=results/paper
if [ ! -d $R/bc ] && ls carry/paper_state.tar.part* >/dev/null 2>&1; then
  cat carry/paper_state.tar.part* | tar xf - && echo "restored $R from carry"
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
budget=${BUDGET:-560}
timeout "$budget" python bench/ppo_sweep.py --bc $R/bc --value $R/value --env "${ENV_SCENES:-D}" \
  --runs ${RUNS:-dense:3e-4} --episodes "${EPISODES:-3000}" --eval-every "${EVERY:-1000}" \
  --deadline $((budget - ${MARGIN:-50})) ${GREEDY:+--greedy} --out-dir runs/sweep 2>&1 \
  | tr '\r' '\n' | grep -v '^$' >"$OUT/sweep.log"
echo "exit ${PIPESTATUS[0]}"; grep -E "episodes:|done in|Error|error" "$OUT/sweep.log" | tail -n 30
cp runs/sweep/sweep.jsonl runs/sweep/settings.json runs/sweep/*.metrics.jsonl "$OUT/" 2>/dev/null
for k in ${KEEP:-}; do
  last=$(ls -d runs/sweep/"$k"/[0-9]* 2>/dev/null | sort -V | tail -n 1)
  [ -n "$last" ] && tar cf "$OUT/ckpt_$k.tar" "$last" "runs/sweep/$k/config.json"
done
ls -la "$OUT"
