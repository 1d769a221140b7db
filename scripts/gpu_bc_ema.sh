#!/usr/bin/env bash
# BC with a moving average of its parameters (`BCConfig.ema_decay`) against its last step, on the GPU
# machine ($OUT set), in one call: the preset's demonstrations in ABC (`train.py --stage all --until
# demos-ABC`, skipped when there), then one BC run per seed of SEEDS at once with EMA (the preset's BC
# otherwise), then each run scored in D twice, as its average and as its last parameters (`task_eval.py
# --raw`), as the pipeline's tasks-bc-all-D step scores the base (20 episodes a task, greedy, evaluation
# phrasings, the same setups, so the files pair episode by episode).
#   PRESET=paper-k20 SEEDS="0 1 2" EMA=0.999 bash scripts/gpu_bc_ema.sh
# TASK_ARGS adds task_eval.py arguments, BC_ARGS train.py ones (a CPU check: PRESET=tiny
# TASK_ARGS="--episodes 1 --max-steps 4" BC_ARGS="--steps-bc 4"). Brings back the scores and logs.
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=${RFTF_JAX_CACHE:-/tmp/xla}
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # the runs share the GPU
PRESET=${PRESET:-paper-k20} SEEDS=${SEEDS:-"0 1 2"} EMA=${EMA:-0.999}
RES=${RES:-runs/$PRESET} W=${W:-runs/bcema}
mkdir -p "$W"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null
t0=$SECONDS
if [ ! -f "$RES/stages/demos-ABC.json" ]; then
  python train.py --stage all --preset "$PRESET" --out "$RES" --until demos-ABC 2>&1 | tr '\r' '\n' \
    | grep -v '^\s*$' | tail -n 5 >"$W/demos.log"
fi
echo "demos: $((SECONDS - t0)) s"; tail -n 2 "$W/demos.log" 2>/dev/null
t0=$SECONDS
for s in $SEEDS; do
  # shellcheck disable=SC2086
  python train.py --stage bc --preset "$PRESET" --data "$RES/demos/ABC" --seed "$s" --ema-decay "$EMA" \
    --out "$W/bc_s$s" ${BC_ARGS:-} 2>&1 | tr '\r' '\n' | grep -v '^step ' >"$W/bc_s$s.log" &
done
wait
echo "bc: $((SECONDS - t0)) s"
t0=$SECONDS
for raw in "" --raw; do
  for s in $SEEDS; do
    # shellcheck disable=SC2086
    python bench/task_eval.py --checkpoint "$W/bc_s$s" --env D --episodes 20 --split eval $raw \
      --out "$W/tasks_D_s$s${raw:+_raw}.json" ${TASK_ARGS:-} >"$W/tasks_D_s$s${raw:+_raw}.log" 2>&1 &
  done
  wait
done
echo "scores: $((SECONDS - t0)) s"
for f in "$W"/tasks_D_*.json; do
  python -c "import json, sys; print(sys.argv[1], round(json.load(open(sys.argv[1]))['mean_task_success'], 4))" "$f"
done
tar cf "$OUT/bcema.tar" "$W"/*.json "$W"/*.log "$W"/bc_s*.metrics.jsonl "$RES"/stages 2>/dev/null
ls -la "$OUT"
