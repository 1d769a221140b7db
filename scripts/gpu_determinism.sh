#!/usr/bin/env bash
# Does MJX's GPU physics repeat bit for bit (bench/determinism.py), on the GPU machine ($OUT set)?
#   N=4096 T=100 bash scripts/gpu_determinism.sh
# Four processes, one at a time, compilation cache off (so each autotunes its own kernels): the
# default XLA flags twice, then --xla_gpu_deterministic_ops=true twice. Each process calls its
# compiled rollout 3 times on the same inputs (repeats within a process); the digests of the four
# first calls say whether processes repeat each other. Writes $OUT/det_<variant>_<run>.json.
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
t0=$(date +%s)
for v in ${VARIANTS:-default deterministic}; do
  case $v in
    default) f="" ;;
    deterministic) f="--xla_gpu_deterministic_ops=true" ;;
    *) echo "unknown variant $v" >&2; exit 2 ;;
  esac
  for run in 1 2; do
    left=$(( ${BUDGET:-560} - ($(date +%s) - t0) ))
    [ "$left" -lt "${MIN_LEFT:-90}" ] && { echo "stopping before $v $run: ${left} s left"; break 2; }
    XLA_FLAGS="$f" timeout "$left" python bench/determinism.py --num-envs "${N:-4096}" --horizon "${T:-100}" \
      --out "$OUT/det_${v}_$run.json" 2>&1 | grep -vi warn | tail -n 4
    echo "$v $run done at $(( $(date +%s) - t0 )) s"
  done
done
python - "$OUT" <<'PY'
import glob, json, os, sys
for f in sorted(glob.glob(os.path.join(sys.argv[1], "det_*.json"))):
    d = json.load(open(f))
    diff = [c.get("envs_differing", 0) for c in d["calls"][1:]]
    print(f"{os.path.basename(f)}: digest {d['digest'][:16]}, within-process repeats {d['repeats_bit_for_bit']} "
          f"(envs differing {diff}), best {d['best_env_steps_per_s']:.0f} env steps/s, compile {d['compile_s']} s")
PY
