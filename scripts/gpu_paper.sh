#!/usr/bin/env bash
# A paper-size preset (default: train.py's, paper-k20) on the GPU machine, in parts that fit one
# device call each (`run` tool, $OUT set).
#   UNTIL=value-check bash scripts/gpu_paper.sh     # part 1: demos, base policies, value model
#   bash scripts/gpu_paper.sh                       # later parts: fine-tuning and evaluation (continues)
#   PRESET=paper RES=runs/p WORKERS=2 BUDGET=555 bash scripts/gpu_paper.sh   # paper in two calls (session 38)
#   PRESET=paper-rel RES=runs/paper-rel bash scripts/gpu_paper.sh   # another preset, another directory
#   PRESET=paper-tuned RES=runs/paper-tuned FROM=runs/paper bash scripts/gpu_paper.sh   # paper's base
#   PRESET=paper-k20 RES=runs/paper-k20 WORKERS=2 BUDGET=555 bash scripts/gpu_paper.sh   # the default
#   PRESET=paper-k20 FT_SEED=1 RES=runs/k20-ft1 FROM=runs/paper-k20 WORKERS=2 bash scripts/gpu_paper.sh
#     # fine-tuning seed 1 from session 45's base (carry/ckpt_{bc,value}.tar, carry/stamps.tar)
#   PPO_SCENES=D FT_SEED=2 ...: the same in D only (train.py --ppo-scenes D), half the work
# RES under an ignored directory (runs/) survives between calls on a warm machine; a tracked one
# (results/paper) is overwritten there by this checkout's copy at every call, so resuming it needs
# carry/ (scripts/paper_carry.sh).
# Each call stops at BUDGET seconds (default 520) and the next resumes: finished steps are skipped,
# bc / value / ppo resume from their last checkpoint, a step cut mid-way otherwise starts again.
# Session 29 (H100, docs/results.md): three calls back to back on one warm machine ran all 24 steps
# of `paper` (then named `paper-mix`; 558 + 562 + 464 s, BUDGET 555 / 560 / 545); session 28's H200
# ran 23 of `paper-handles` in 558 + 532 + 94 s. The whole run fits one session's device time when
# a machine comes at the first try (a warm machine keeps runs/ and the XLA cache, so the next call
# must follow within its 30 s of idle). Stale state in carry/ from another preset config
# makes the first changed step stop with an error: delete carry/ when the preset changes.
# A part restores what the previous one packed (carry/paper_state.tar*, put there from its $OUT) and
# packs the stamps, summaries, metrics and the latest checkpoints into $OUT again, in parts below the
# 16 MiB a returned file may have.
set -uo pipefail
export RFTF_MJX_IMPL=${RFTF_MJX_IMPL:-jax} PYTHONUNBUFFERED=1 RFTF_JAX_CACHE=${RFTF_JAX_CACHE:-/tmp/xla}
PRESET=${PRESET:-paper-k20}
RES=${RES:-results/$PRESET}
if ls carry/paper_state.tar.part* >/dev/null 2>&1; then
  cat carry/paper_state.tar.part* | tar xf - && echo "restored $(ls $RES/stages | wc -l) stamps"
fi
# FROM=runs/paper starts a preset that shares paper's base (paper-tuned) from that run's finished
# steps: a step's stamp hashes its config and inputs, not the preset's name, so the steps of the
# base (demos, BC, value, the base's evaluations) are skipped; the fine-tuned policies' stamps are
# left behind (another config: they would stop the run). A missing FROM is restored from
# carry/ckpt_*.tar and carry/stamps.tar (what BRING=1 scripts/gpu_ppo_sweep.sh returns), which hold
# the directory they were packed from (runs/paper so far): FROM must name it.
if [ -n "${FROM:-}" ] && [ ! -d "$RES/stages" ]; then
  if [ ! -d "$FROM/bc" ]; then for f in carry/ckpt_*.tar carry/stamps.tar; do tar xf "$f"; done; fi
  if [ ! -d "$FROM/bc" ] || [ ! -d "$FROM/value" ] || [ ! -d "$FROM/stages" ]; then
    echo "FROM=$FROM has no bc/, value/ and stages/ (carry/ckpt_bc.tar holds $(tar tf carry/ckpt_bc.tar 2>/dev/null | head -n 1))"
    exit 2
  fi
  mkdir -p "$RES/stages" && cp -r "$FROM/bc" "$FROM/value" "$RES/"
  # the base's training logs (the summary's value-model curve); stamps.tar before session 33 lacks them
  for f in "$FROM"/bc.*.jsonl "$FROM"/value.*.jsonl; do [ -f "$f" ] && cp "$f" "$RES/"; done
  for f in "$FROM"/stages/*.json; do
    case $(basename "$f") in
      ppo-* | tasks-ppo-* | eval-ppo-*) ;;
      # evaluations stamped before session 33 lack the per-chain / per-episode lists the summary's
      # paired differences need: left behind, they run again
      eval-*) grep -q '"chain_lengths"' "$f" && cp "$f" "$RES/stages/" ;;
      tasks-*) grep -q '"success": \[' "$f" && cp "$f" "$RES/stages/" ;;
      *) cp "$f" "$RES/stages/" ;;
    esac
  done
  echo "started $RES from $FROM: $(ls "$RES/stages" | tr '\n' ' ')"
fi
# WORKERS=2: two processes walk the protocol on the one GPU (`pipeline.step_owner` deals the steps),
# so one compiles while the other runs; train.py turns JAX's preallocation off for them (it takes 75%
# of the device's memory per process otherwise). The second worker's log is $RES/worker1.log, copied
# to $OUT. Session 38 (H200): all 24 steps of `paper` in two calls (556 s + 501 s, BUDGET 555) against
# session 29's three calls with one worker on an H100 (1,584 s).
# FT_SEED=N: train.py --finetune-seed N, the fine-tuning runs' seed; with FROM= (a run of the same
# preset) only fine-tuning and what follows it run again.
# DETERMINISTIC=1: train.py --deterministic (XLA's deterministic GPU ops: bit-for-bit repeatable
# physics, 20-23% less throughput on an H200, session 39), so that two rebuilds can agree.
WORKERS=${WORKERS:-1}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
t0=$(date +%s)
timeout "${BUDGET:-520}" python train.py --stage all --preset "$PRESET" --out "$RES" --workers "$WORKERS" \
  ${UNTIL:+--until "$UNTIL"} ${DETERMINISTIC:+--deterministic} ${FT_SEED:+--finetune-seed "$FT_SEED"} \
  ${PPO_SCENES:+--ppo-scenes "$PPO_SCENES"} 2>&1 | tr '\r' '\n' | grep -v '^$' >"$OUT/paper.log"
code=${PIPESTATUS[0]}
# a worker started by the process `timeout` stopped would run on into the next call
pkill -f "rftf_jax.pipeline" && sleep 2
echo "exit $code after $(( $(date +%s) - t0 )) s"; tail -n 40 "$OUT/paper.log"
[ -f "$RES/worker1.log" ] && tr '\r' '\n' <"$RES/worker1.log" | grep -v '^$' >"$OUT/worker1.log" \
  && tail -n 15 "$OUT/worker1.log"
# only the newest checkpoint of each run travels back, and only while a step that reads it is still to
# run (the returned files have a size limit: four fine-tuned policies besides the BC ones passed it
# once); the datasets stay: the later parts don't read them. KEEP_PPO="D-dense D-sparse" brings those
# fine-tuned policies back anyway (for evaluations run elsewhere).
wanted() {  # wanted CONSUMER_STEP...: true while some consumer has no stamp yet
  for s in "$@"; do [ -f "$RES/stages/$s.json" ] || return 0; done
  return 1
}
ppo_steps=$(for s in $(echo "${PPO_SCENES:-ABC,D}" | tr , ' '); do echo "ppo-$s-dense ppo-$s-sparse"; done)
keep=$(for d in $RES/bc $RES/bc-k* $RES/value $RES/ppo/*-*; do
  [ -d "$d" ] || continue
  case $d in
    */bc) wanted value tasks-bc-all-D tasks-bc-all-ABC eval-base $ppo_steps || continue ;;
    */bc-k*) wanted "tasks-$(basename "$d")-D" || continue ;;
    */value) wanted $ppo_steps || continue ;;
    */ppo/*) r=$(basename "$d")
      case " ${KEEP_PPO:-} " in *" $r "*) ;; *) wanted "tasks-ppo-$r-D" "eval-ppo-$r" || continue ;; esac ;;
  esac
  ls -d "$d"/[0-9]* 2>/dev/null | sort -V | tail -n 1; done)
tar cf - $RES/stages $RES/*.json $RES/*.md $RES/*.jsonl $RES/ppo/*.jsonl $RES/ppo/*.json $RES/figures $(for k in $keep; do echo "$k" "$(dirname "$k")/config.json"; done) 2>/dev/null \
  | split -b 15m - "$OUT/paper_state.tar.part"
ls -la "$OUT"
