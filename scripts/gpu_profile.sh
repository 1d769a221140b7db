#!/usr/bin/env bash
# Where a control step's time goes on the GPU machine ($OUT set): bench/pipeline.py traces one more
# call of the env rollout (random actions) and of the full iteration, and sums the device time under
# the named scopes of the step (env_ik, env_physics, env_refresh, env_info_obs, env_divergence,
# task_rules, episode_end, policy; value_scoring, ppo_update in the iteration):
#   N=4096 T=25 bash scripts/gpu_profile.sh
# Writes $OUT/profile.json and, when under 15 MB, each benchmark's perfetto trace (ui.perfetto.dev).
# At the fine-tuning horizon profile one benchmark a call (WHAT=iteration T=360 N=1024 LIMIT=500): in
# session 49 (H100) the env's traced call at 1,024 x 360 alone took 150 s under CUPTI, and the
# iteration's compile and traced call did not fit in the rest of a 400 s LIMIT.
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1
prof=/tmp/rftf_profile
timeout "${LIMIT:-300}" python bench/pipeline.py --what "${WHAT:-env,iteration}" --num-envs "${N:-4096}" \
  --horizon "${T:-25}" --reps 1 --profile "$prof" --out "$OUT/profile.json" 2>&1 | tail -n 5
echo "profile exit ${PIPESTATUS[0]}"
for d in "$prof"/*/; do
  f=$(find "$d" -name perfetto_trace.json.gz | head -n 1)
  [ -n "$f" ] && [ "$(stat -c %s "$f")" -lt 15000000 ] && cp "$f" "$OUT/trace_$(basename "$d").json.gz"
done
python - "$OUT/profile.json" <<'PY'
import json, sys
for row in json.load(open(sys.argv[1]))["rows"]:
    s = (row.get("profile") or {}).get("summary") or {}
    print(row["what"], row.get("env_steps_per_s"), "device", s.get("device_total_ms"), "ms, unmatched",
          s.get("device_unmatched_ms"))
    for r in (s.get("device_by_scope") or s.get("host_by_scope") or [])[:24]:
        print(f"  {r['name']:<40} {r['ms']:>10.1f} ms")
PY
