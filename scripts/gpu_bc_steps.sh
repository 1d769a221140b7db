#!/usr/bin/env bash
# Single-task success in D against BC's number of optimiser steps, on the GPU machine ($OUT set): the
# preset's demonstrations and base (`train.py --stage all --preset $PRESET --until bc --workers 2`),
# then the same BC run resumed to each count of STEPS (a constant learning rate, so a resumed run is the
# longer run), each count's checkpoint kept and scored as the pipeline's tasks-bc-all-D step scores the
# base (bench/task_eval.py, 20 episodes a task, greedy, the same setups for every checkpoint, so the
# files pair episode by episode) while BC goes on; the last count also in ABC with training phrasings.
#   STEPS="12000 24000 48000" bash scripts/gpu_bc_steps.sh
# TASK_ARGS adds bench/task_eval.py arguments (a CPU check: TASK_ARGS="--episodes 1 --max-steps 4").
# The state lives under runs/ (ignored), which a warm machine keeps between calls: a call stops before
# DEADLINE seconds and the same command in the next call goes on (finished parts are skipped, BC
# resumes from its last checkpoint). Brings back one tar of the scores, logs and the last checkpoint.
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=${RFTF_JAX_CACHE:-/tmp/xla}
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # BC and the scoring share the GPU
PRESET=${PRESET:-paper} STEPS=${STEPS:-"12000 24000 48000"} DEADLINE=${DEADLINE:-560}
RES=${RES:-runs/$PRESET} W=${W:-runs/bcsteps}
left() { echo $((DEADLINE - SECONDS > 1 ? DEADLINE - SECONDS : 1)); }
mkdir -p "$W"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
pack() {
  wait
  for f in "$W"/tasks_*.json; do
    [ -f "$f" ] && python -c "import json, sys; d = json.load(open(sys.argv[1])); print(sys.argv[1], round(d['mean_task_success'], 4))" "$f"
  done
  last=$(ls -d "$W"/bc_*/ 2>/dev/null | sort -V | tail -n 1)
  tar cf "$OUT/bcsteps.tar" "$W"/*.json "$W"/*.log "$W"/run.metrics.jsonl "$RES"/stages ${last:+$last} 2>/dev/null
  ls -la "$OUT"
}
if [ ! -f "$RES/stages/bc.json" ]; then
  t0=$SECONDS
  timeout "$(left)" python train.py --stage all --preset "$PRESET" --out "$RES" --until bc --workers 2 2>&1 \
    | tr '\r' '\n' | grep -v '^$' >"$W/pipeline.log"
  echo "== pipeline to bc: exit ${PIPESTATUS[0]} after $((SECONDS - t0)) s"; grep -v "^step " "$W/pipeline.log" | tail -n 8
fi
[ -f "$RES/stages/bc.json" ] || { pack; exit 1; }
if [ ! -d "$W/run" ]; then
  cp -r "$RES/bc" "$W/run.tmp" && cp "$RES/bc.metrics.jsonl" "$W/run.metrics.jsonl" && mv "$W/run.tmp" "$W/run"
fi
score() {  # steps env split: in the background, once
  local out="$W/tasks_$2_$1.json"
  [ -f "$out" ] && return
  timeout "$(left)" python bench/task_eval.py --checkpoint "$W/bc_$1" --env "$2" --episodes 20 --split "$3" \
    --out "$out" ${TASK_ARGS:-} >"$W/tasks_$2_$1.log" 2>&1 &
}
done_k=""
for k in $STEPS; do
  if [ ! -d "$W/bc_$k" ]; then
    t0=$SECONDS
    timeout "$(left)" python train.py --stage bc --preset "$PRESET" --data "$RES/demos/ABC" --out "$W/run" \
      --steps-bc "$k" 2>&1 | tr '\r' '\n' | grep -v '^$' >"$W/bc_$k.log"
    echo "== bc to $k: exit ${PIPESTATUS[0]} after $((SECONDS - t0)) s"; grep "^step " "$W/bc_$k.log" | tail -n 1
    [ -d "$W/run/$k" ] || break
    rm -rf "$W/bc_$k.tmp" && mkdir "$W/bc_$k.tmp" && cp -r "$W/run/$k" "$W/run/config.json" "$W/bc_$k.tmp/" \
      && mv "$W/bc_$k.tmp" "$W/bc_$k"
  fi
  score "$k" D eval
  done_k=$k
done
[ -n "$done_k" ] && [ "$done_k" = "${STEPS##* }" ] && score "$done_k" ABC train
pack
