#!/usr/bin/env bash
# More fine-tuning seeds from one finished protocol run's base, on the GPU machine ($OUT set), in
# calls of BUDGET seconds back to back on one warm machine (its runs/ and XLA cache stay):
#   JOBS="1:D 2:D 1:ABC,D" PRESET=paper-k20 FROM=runs/paper-k20 bash scripts/gpu_ft_seeds.sh
# Job SEED:SCENES is scripts/gpu_paper.sh with FT_SEED=SEED PPO_SCENES=SCENES FROM=$FROM in
# runs/$TAG-ft$SEED (TAG defaults to k20), so "1:ABC,D" after "1:D" adds the ABC runs to seed 1's
# directory. Each call skips the jobs finished in earlier calls, resumes the one cut and starts the
# next while at least MIN_LEFT seconds are left. FROM is restored from carry/ckpt_*.tar and
# carry/stamps.tar when missing (carry [".whl", "carry"]). Everything comes back as
# calls.tar.part* (a call returns at most 8 files): jobs/s<SEED>-<SCENES>/ with each job's logs and
# its paper_state.tar.part* (the stamps, summary and metrics; `cat | tar xf -` gives runs/...).
set -uo pipefail
t0=$(date +%s)
budget=${BUDGET:-555}
O=$OUT
PRESET=${PRESET:-paper-k20}
FROM=${FROM:-runs/$PRESET}
TAG=${TAG:-k20}
mkdir -p "$O/jobs" runs
for job in ${JOBS:-1:D 2:D}; do
  seed=${job%%:*} scenes=${job#*:}
  name=s$seed-${scenes/,/}
  if [ -f "runs/done-$name" ]; then echo "$name: finished in an earlier call"; continue; fi
  left=$((budget - ($(date +%s) - t0)))
  if [ "$left" -lt "${MIN_LEFT:-90}" ]; then echo "$name: not started, $left s left"; break; fi
  mkdir -p "$O/jobs/$name"
  OUT=$O/jobs/$name PRESET=$PRESET FT_SEED=$seed PPO_SCENES=$scenes RES=runs/$TAG-ft$seed FROM=$FROM \
    WORKERS=${WORKERS:-2} BUDGET=$left bash scripts/gpu_paper.sh >"$O/jobs/$name/gpu_paper.out" 2>&1
  grep -q "^exit 0 after" "$O/jobs/$name/gpu_paper.out" && touch "runs/done-$name"
  grep -E "^exit|started|restored" "$O/jobs/$name/gpu_paper.out" | sed "s/^/$name: /"
done
(cd "$O" && tar cf - jobs | split -b 15m - calls.tar.part && rm -rf jobs)
ls -la "$O"
