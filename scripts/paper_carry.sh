#!/usr/bin/env bash
# Builds carry/paper_state.tar.part* for `scripts/gpu_paper.sh` from the committed results/paper/
# (stamps, metrics) and a directory of checkpoints kept outside git (CKPTS, laid out as
# results/paper/<run>/<step>), leaving out the stamps named in REDO so that those steps run again:
#   CKPTS=runs/paper_gpu_2026-12-22 REDO="ppo-D-dense ppo-D-sparse tasks-ppo-D-dense-D tasks-ppo-D-sparse-D" \
#     bash scripts/paper_carry.sh
# Keep CKPTS to what later steps read (carry holds 64 MiB with the 17 MB of wheels). Session 24:
# bc, value and ppo/ABC-sparse; its D-tuned checkpoints did not come back, so those four steps run again
# before the last evaluations. Then call the GPU with carry [".whl", "carry"] and PRESET=paper (the
# script's default preset is paper-k20).
set -euo pipefail
: "${CKPTS:?set CKPTS to the directory holding results/paper/<run>/<step> checkpoints}"
tmp=$(mktemp -d)
mkdir -p "$tmp/results"
cp -r results/paper "$tmp/results/"
cp -r "$CKPTS"/results/paper/. "$tmp/results/paper/"
for s in ${REDO:-}; do
  f="$tmp/results/paper/stages/$s.json"
  [ -f "$f" ] || { echo "no stamp $s in results/paper/stages" >&2; exit 2; }
  rm "$f"
done
rm -rf carry && mkdir -p carry
(cd "$tmp" && tar cf - results) | split -b 15m - carry/paper_state.tar.part
rm -rf "$tmp"
du -sh carry && ls carry
