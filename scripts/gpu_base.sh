#!/usr/bin/env bash
# A preset's base policy on the GPU machine ($OUT set), in one call: its demonstrations and behaviour
# cloning (`train.py --stage all --preset $PRESET --until bc`), then single-task success, 20 episodes
# a task, greedy, as the pipeline's tasks-bc-all-D (D, evaluation phrasings) and tasks-bc-all-ABC
# (ABC, training phrasings) steps measure it (bench/task_eval.py, the same seeds), both at once (two
# processes on one GPU: neither preallocates). Brings back the logs, the two JSONs, the stamps and the
# BC checkpoint.
#   PRESET=paper-handles BUDGET_BC=400 bash scripts/gpu_base.sh   # default PRESET=paper-rel (session 26)
# DETERMINISTIC=1: every process with XLA's deterministic GPU ops (rftf_jax/determinism.py; session 39:
# the env rollout then repeats bit for bit, 20-23% slower); two such calls into different RES should
# give the same demonstrations, BC and success table (untried: BC's kernels were not checked).
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=${RFTF_JAX_CACHE:-/tmp/xla}
PRESET=${PRESET:-paper-rel}
[ -n "${DETERMINISTIC:-}" ] && export XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_deterministic_ops=true"
# under runs/ (ignored): it survives between calls on a warm machine, where gpu_paper.sh can go on with it:
#   PRESET=$PRESET RES=runs/$PRESET bash scripts/gpu_paper.sh
RES=${RES:-runs/$PRESET}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
timeout "${BUDGET_BC:-380}" python train.py --stage all --preset "$PRESET" --out "$RES" --until bc 2>&1 \
  | tr '\r' '\n' | grep -v '^$' >"$OUT/bc.log"
echo "exit ${PIPESTATUS[0]}"; grep -v "^step " "$OUT/bc.log" | tail -n 15
XLA_PYTHON_CLIENT_PREALLOCATE=false python bench/task_eval.py --checkpoint "$RES/bc" --env D --episodes 20 --split eval --out "$OUT/tasks_D.json" \
  >"$OUT/tasks_D.log" 2>&1 &
XLA_PYTHON_CLIENT_PREALLOCATE=false python bench/task_eval.py --checkpoint "$RES/bc" --env ABC --episodes 20 --split train --out "$OUT/tasks_ABC.json" \
  >"$OUT/tasks_ABC.log" 2>&1 &
wait
tail -n 2 "$OUT/tasks_D.log" "$OUT/tasks_ABC.log"
last=$(ls -d "$RES"/bc/[0-9]* 2>/dev/null | sort -V | tail -n 1)
tar cf "$OUT/${PRESET//-/_}_state.tar" "$RES"/stages "$RES"/*.jsonl ${last:+$last $RES/bc/config.json} 2>/dev/null
ls -la "$OUT"
