#!/usr/bin/env bash
# bench/ppo_sweep.py on the GPU machine ($OUT set), from the paper preset's base policy and value model:
#   RUNS="dense:1e-3 sparse:1e-3 dense:3e-4" KEEP="dense-lr0.001" bash scripts/gpu_ppo_sweep.sh
# reads $R/{bc,value} (R defaults to results/paper; restored from carry/paper_state.tar.part*, as
# scripts/paper_carry.sh builds it, when missing). BUILD=1 with R under runs/ (kept by a warm machine)
# first trains them there: the paper preset's demonstrations, BC, value model and its check, without
# the BC budget runs (~400 s on an H100 in session 29's stamps); a step already stamped is skipped.
# The sweep continues what runs/sweep holds (bench/ppo_sweep.py skips logged rows), so the same command
# may run in several calls on one warm machine, each cut at BUDGET seconds. Results land in $OUT
# (sweep.jsonl; logs.tar: the logs, settings and the runs' metrics); KEEP names runs whose last
# checkpoint comes back too, BRING=1 the base policy and value model (carry them back as
# carry/ckpt_*.tar, carry/stamps.tar); BENCH_BC=1 times BC with one step per device call against 20
# (bench/bc_chunk.py); KL=k2 fine-tunes with the k2 KL estimator, KLC and KLT set the KL penalty's
# initial coefficient (0: none) and target. A run in RUNS may name an advantage norm, dense:1e-3:task;
# SEEDS="0 1 2" fine-tunes each run with each of these seeds (evaluation setups unchanged).
# Session 30 (H200): BUILD=1 BRING=1 BENCH_BC=1 ran the build in 191 s. Session 31 (H200):
# RUNS="dense:1e-3:task sparse:1e-3:task dense:1e-3" KL=k2 EPISODES=5000 EVERY=2500 GREEDY=1, then
# more, from carry/ckpt_*.tar. Session 32 (H200): the same runs with KLC=0, EPISODES 5000, 5000, 7500
# in three calls; there a new run's first chunk (~150 s with its compile) started inside MARGIN=105 and
# the timeout cut its evaluation (the next call scored the checkpoint). Since then ppo_sweep starts a
# chunk only when one as long as the call's longest so far still ends by its deadline, and MARGIN
# (default 60) covers only what runs after the sweep.
# To add runs to an earlier sweep on a fresh machine, carry runs/sweep holding its sweep.jsonl and
# settings.json (from that call's $OUT and logs.tar): every row logged there, the base's included,
# is skipped; the evaluators then compile for the first new row instead (~105 s a mode on a fresh
# H200, session 36).
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=${RFTF_JAX_CACHE:-/tmp/xla}
R=${R:-results/paper}
t0=$(date +%s)
budget=${BUDGET:-560}
if [ ! -d $R/bc ] && ls carry/paper_state.tar.part* >/dev/null 2>&1; then
  cat carry/paper_state.tar.part* | tar xf - && echo "restored $R from carry"
fi
if [ ! -d $R/bc ] && ls carry/ckpt_bc.tar >/dev/null 2>&1; then  # what BRING=1 returned earlier
  for f in carry/ckpt_*.tar carry/stamps.tar; do tar xf "$f"; done && echo "restored $R from carry/ckpt_*"
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
if [ -n "${BUILD:-}" ]; then
  timeout "$budget" python -c "import dataclasses, sys; from rftf_jax import pipeline
p = dataclasses.replace(pipeline.get_preset('paper'), bc_budgets=())
pipeline.run('paper', out=sys.argv[1], preset=p, until='value-check')" "$R" 2>&1 \
    | tr '\r' '\n' | grep -v '^$' >>"$OUT/build.log"
  echo "build exit ${PIPESTATUS[0]} after $(( $(date +%s) - t0 )) s"; grep -E "done|skip|Error" "$OUT/build.log" | tail -n 12
fi
if [ -n "${BENCH_BC:-}" ] && [ -d $R/demos/ABC ]; then  # BC steps/s, one step a call against 20
  timeout 200 python bench/bc_chunk.py --data $R/demos/ABC --chunks 1 20 --steps 1200 --warmup 200 \
    --out "$OUT/bc_chunk.json" 2>&1 | tail -n 3
fi
left=$(( budget - ($(date +%s) - t0) ))
# the first evaluation compiles for ~150 s (H100): not worth starting when the call ends before
if [ -d $R/value ] && [ "$left" -gt "${MIN_LEFT:-200}" ]; then
  timeout "$left" python bench/ppo_sweep.py --bc $R/bc --value $R/value --env "${ENV_SCENES:-D}" \
    --runs ${RUNS:-dense:1e-3} --episodes "${EPISODES:-2000}" --eval-every "${EVERY:-1000}" \
    --deadline $((left - ${MARGIN:-60})) ${GREEDY:+--greedy} ${KL:+--kl-estimator $KL} \
    ${KLC:+--kl-coef $KLC} ${KLT:+--kl-target $KLT} ${SEEDS:+--train-seeds $SEEDS} --out-dir runs/sweep 2>&1 \
    | tr '\r' '\n' | grep -v '^$' >>"$OUT/sweep.log"
  echo "sweep exit ${PIPESTATUS[0]}"; grep -E "episodes:|done in|Error|error" "$OUT/sweep.log" | tail -n 30
fi
# a call returns at most 8 files (session 30 lost a sweep.jsonl to that): sweep.jsonl on its own, the
# small files in one logs.tar, then the checkpoints
cp runs/sweep/sweep.jsonl "$OUT/" 2>/dev/null
(cd runs/sweep 2>/dev/null && tar cf "$OUT/logs.tar" settings.json ./*.metrics.jsonl 2>/dev/null)
(cd "$OUT" && tar rf logs.tar sweep.log build.log bc_chunk.json 2>/dev/null; rm -f sweep.log build.log bc_chunk.json)
for k in ${KEEP:-}; do
  last=$(ls -d runs/sweep/"$k"/[0-9]* 2>/dev/null | sort -V | tail -n 1)
  [ -n "$last" ] && tar cf "$OUT/ckpt_$k.tar" "$last" "runs/sweep/$k/config.json"
done
if [ -n "${BRING:-}" ]; then
  for k in bc value; do
    last=$(ls -d $R/$k/[0-9]* 2>/dev/null | sort -V | tail -n 1)
    [ -n "$last" ] && tar cf "$OUT/ckpt_$k.tar" "$last" "$R/$k/config.json"
  done
  tar cf "$OUT/stamps.tar" $R/stages $R/*.json $R/*.jsonl 2>/dev/null  # the logs: the summary's value curve
fi
ls -la "$OUT"
