#!/usr/bin/env bash
# The cold 60 s benchmarks (bench/finetune_budget.py and bench/eval_chains.py at the paper's size, JAX
# implementation, compilation cache off) for this tree ("new") against an older commit ("old"), one
# process at a time on the same GPU machine ($OUT set). Here, in the repo root, before the call:
#   rm -rf oldcode && mkdir oldcode && git archive REV rftf_jax bench scenes | tar xf - -C oldcode
# (1.2 MB, untracked: it travels with the tree). On the machine, after the wheel install:
#   JOBS="budget:new budget:old eval:new eval:old" LIMIT=135 bash scripts/gpu_ab.sh
# A job "overhead:new" is bench/pipeline.py's iteration against physics at the fine-tuning horizon
# (WHAT=physics,iteration SWEEP=1024,2048 T=360 REPS=2; every program compiled at once, then timed alone).
# A job "eval:new:ckpt" starts from the checkpoint $CKPT (default /tmp/random_policy, which the script
# writes with bench/random_policy.py when it is missing: a random paper policy) instead of initialising
# parameters in the timed process, as eval.py and train.py's evaluations do.
# The old code runs with PYTHONPATH=/tmp/site only, so bench/benchlib.py puts oldcode/ first on
# sys.path. Also runs bench/eager_compile.py (the cost of one eager small program on this device).
# Session 41 (one H100, REV=cbd4211 against 4c23c00, whose small.py forerunner of eager_compile.py ran): budget new
# 109.7 s, old 117.2 s; eval new 138.8 s (old not run: the session's device time ran out).
set -u
export RFTF_MJX_IMPL=jax PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
L=${LIMIT:-140}
python bench/eager_compile.py --out "$OUT/eager_compile.json"
for job in ${JOBS:-budget:new budget:old eval:new eval:old}; do
  IFS=: read -r what root ck <<<"$job"
  extra=() tag=${what}_$root
  if [ -n "$ck" ]; then
    CKPT=${CKPT:-/tmp/random_policy} tag=${tag}_ckpt
    [ -d "$CKPT" ] || PYTHONPATH=/tmp/site:$PWD python bench/random_policy.py --out "$CKPT"
    extra=(--checkpoint "$CKPT")
  fi
  pp=/tmp/site:$PWD dir=$PWD
  [ "$root" = old ] && pp=/tmp/site dir=$PWD/oldcode
  case $what in
    budget) cmd=("$dir/bench/finetune_budget.py" --episodes 1000 --num-envs 1000 --horizon 360) ;;
    eval) cmd=("$dir/bench/eval_chains.py" --num-sequences 1000 --max-steps 360) ;;
    overhead) cmd=("$dir/bench/pipeline.py" --what "${WHAT:-physics,iteration}" --sweep "${SWEEP:-1024,2048}"
      --horizon "${T:-360}" --max-minibatch 9000 --reps "${REPS:-2}" --parallel-compile --deadline $((L - 60))) ;;
    *) echo "unknown job $job (budget:new, eval:old, overhead:new, ...)"; continue ;;
  esac
  t0=$SECONDS
  PYTHONPATH=$pp timeout "$L" python "${cmd[@]}" "${extra[@]}" --out "$OUT/$tag.json" >"$OUT/$tag.log" 2>&1
  echo "== $tag: exit $? after $((SECONDS - t0)) s"; tail -n 1 "$OUT/$tag.log"
done
