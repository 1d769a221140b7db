#!/usr/bin/env bash
# What the constraint solver's caps cost and buy, on the GPU machine ($OUT set): for each variant
# "ITERATIONS:LS_ITERATIONS:TOLERANCE" (empty fields keep the XML's 6:8:1e-8), the env rollout's rate
# (bench/pipeline.py --what env, random actions) and the scripted expert's success per task and scene
# (bench/expert_tasks.py, same seed for every variant, so the cells are paired):
#   VARIANTS="6:8: 6:4: 6:2: 4:4:" N=4096 T=25 EPISODES=20 bash scripts/gpu_solver.sh
# Writes $OUT/env_<variant>.json and $OUT/tasks_<variant>.json (at most 8 files come back: 4 variants).
# Put the baseline (6:8:) first: the budget stops the last variants, and a variant is only worth
# its baseline on the same machine (session 36 listed it second and lost it).
# Session 39 (H200): VARIANTS="6:8: 6:8:1e-5" EPISODES=20 in 369 s: 75,422 against 97,437 env steps/s,
# the expert 2,150 and 2,151 of 2,160, no cell under 90% either way. The GPU's physics does not repeat
# by default (bench/determinism.py), so "paired" cells differ by noise too.
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=${RFTF_JAX_CACHE:-/tmp/xla}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
t0=$(date +%s)
for v in ${VARIANTS:-6:8: 6:4: 6:2: 4:4:}; do
  IFS=: read -r it ls tol <<<"$v"
  flags=()
  [ -n "$it" ] && flags+=(--solver-iterations "$it")
  [ -n "$ls" ] && flags+=(--ls-iterations "$ls")
  [ -n "$tol" ] && flags+=(--solver-tolerance "$tol")
  tag=$(echo "${it:-6}_${ls:-8}_${tol:-1e-8}" | tr -c 'A-Za-z0-9_.\n-' '_')
  left=$(( ${BUDGET:-560} - ($(date +%s) - t0) ))
  [ "$left" -lt "${MIN_LEFT:-120}" ] && { echo "stopping before $v: ${left} s left"; break; }
  timeout "$left" python bench/pipeline.py --what env --num-envs "${N:-4096}" --horizon "${T:-25}" \
    --reps 2 "${flags[@]}" --out "$OUT/env_$tag.json" 2>&1 | tail -n 2
  left=$(( ${BUDGET:-560} - ($(date +%s) - t0) ))
  [ "${EPISODES:-20}" -gt 0 ] && timeout "$left" python bench/expert_tasks.py --episodes "${EPISODES:-20}" \
    "${flags[@]}" --out "$OUT/tasks_$tag.json" 2>&1 | grep -E "^tasks >=|Error" | tail -n 2
  echo "$v done at $(( $(date +%s) - t0 )) s"
done
python - "$OUT" <<'PY'
import glob, json, os, sys
for f in sorted(glob.glob(os.path.join(sys.argv[1], "env_*.json"))):
    tag = os.path.basename(f)[4:-5]
    rate = json.load(open(f))["rows"][0]["env_steps_per_s"]
    t = os.path.join(sys.argv[1], f"tasks_{tag}.json")
    line = f"{tag:>16}: {rate:>10.0f} env steps/s"
    if os.path.exists(t):
        cells = [c for s in json.load(open(t))["per_scene"].values() for c in s.values()]
        ok = sum(c["successes"] for c in cells)
        line += f"; expert {ok}/{sum(c['episodes'] for c in cells)}, {sum(c['rate'] < 0.9 for c in cells)} cells < 90%"
    print(line)
PY
