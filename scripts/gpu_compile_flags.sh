#!/usr/bin/env bash
# The two end-to-end 60 s goals of issue 9 (the paper's fine-tuning budget, the 1000-chain
# evaluation) under XLA flag sets, on the GPU machine ($OUT set), compilation cache off:
#   VARIANTS="default autotune0" bash scripts/gpu_compile_flags.sh [budget] [eval]
# Each (benchmark, variant) is its own process, one at a time, so compiles do not contend.
# Variants: default (no XLA_FLAGS), autotune0 (--xla_gpu_autotune_level=0: no timing of candidate
# GEMM/fusion kernels while compiling; XLA's heuristics pick), notriton (autotune0 and
# --xla_gpu_enable_triton_gemm=false), llvmpar (--xla_gpu_enable_llvm_module_compilation_parallelism=true:
# the program's LLVM module split and compiled on several host threads; off by default, recommended by
# NVIDIA's JAX-Toolbox; session 39: not a flag of jax 0.11.2's XLA, which stops at "Unknown flag").
# warm: no flags, JAX's persistent compilation cache in a fresh directory, run twice (warm1 fills the
# cache, so it is a cold run that also writes; warm2 loads the programs: what a second run on the same
# machine sees).
# Writes $OUT/{budget,eval}_<variant>.json and one log ($OUT/compile_flags.log).
# Session 34 (one H200): default 141.3 s (budget) and 145.6 s (eval) end to end; autotune0 ran past
# LIMIT=150 in both, so no faster (docs/benchmarks.md).
# Session 39 (one H200): VARIANTS="default llvmpar warm" budget: 115.3 s cold, warm1 128.6, warm2 45.7 s;
# VARIANTS=warm eval: 115.1 s, then 55.2 s.
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=
what=${*:-budget eval}
flags_of() {
  case $1 in
    default) echo "" ;;
    autotune0) echo "--xla_gpu_autotune_level=0" ;;
    notriton) echo "--xla_gpu_autotune_level=0 --xla_gpu_enable_triton_gemm=false" ;;
    llvmpar) echo "--xla_gpu_enable_llvm_module_compilation_parallelism=true" ;;
    warm) echo "" ;;
    *) echo "unknown variant $1" >&2; return 1 ;;
  esac
}
for w in $what; do
  for v in ${VARIANTS:-default autotune0}; do
    f=$(flags_of "$v") || exit 2
    case $w in
      budget) cmd=(python bench/finetune_budget.py --episodes 1000 --num-envs 1000 --horizon 360) ;;
      eval) cmd=(python bench/eval_chains.py --num-sequences 1000 --max-steps 360) ;;
      *) echo "unknown benchmark $w (budget, eval)" >&2; exit 2 ;;
    esac
    runs=("$v") extra=()
    [ "$v" = warm ] && runs=(warm1 warm2) extra=(--cache "/tmp/xla-warm-$w-$$")
    for tag in "${runs[@]}"; do
      echo "== $w $tag XLA_FLAGS='$f'"
      XLA_FLAGS="$f" timeout "${LIMIT:-200}" "${cmd[@]}" "${extra[@]}" --out "$OUT/${w}_$tag.json" >>"$OUT/compile_flags.log" 2>&1
      echo "exit $?"
      python - "$OUT/${w}_$tag.json" <<'EOF'
import json, sys
try:
    d = json.load(open(sys.argv[1]))
except OSError:
    sys.exit(0)
row = {"end_to_end_s": d.get("end_to_end_s"), **d.get("timeline_s", {})}
row.update({k: d[k] for k in ("env_steps_per_s_run", "env_steps_per_s", "chunk_s") if k in d})
row.update((d.get("compile") or {}).get("events") or {})
print(json.dumps(row))
EOF
    done
  done
done
