#!/usr/bin/env bash
# Installs warp-lang (MJX's Warp implementation) on the GPU machine, whose carry limit (64 MiB a call,
# the working tree included) is below the wheel's 149 MB. On this machine, in the repo root, once,
# after `bash ../shared/device/fetch-wheels.sh` made .whl/:
#   bash scripts/gpu_warp.sh pack
# packs the installed warp (without warp-clang.so, Warp's CPU compiler, and its tests and examples:
# 82.5 MB of xz for 1.18.0) and splits it so that part A (.wpc/) travels with .whl and the tree and
# each later part (.wpd/, .wpe/, ...) with the tree alone. The split is computed from the tree's size:
# two parts fitted until the tree passed about 15 MB (18.2 MB in session 48: three parts).
# Call 1 (carry .whl .wpc): the usual wheel install into /tmp/site, then `bash scripts/gpu_warp.sh stash`;
# each next call on the same warm machine carries the next part and stashes it too; the last one, with
# all parts stashed, `export PYTHONPATH=/tmp/site:$PWD; source scripts/gpu_warp.sh` installs. The
# machine is let go after 30 s idle, so the calls must follow at once. Parts are found under any .wp?/.
if [ "${1:-}" = pack ]; then
  set -e
  sp=$(python -c "import os, warp; print(os.path.dirname(os.path.dirname(warp.__file__)))")
  ver=$(python -c "import warp; print(warp.__version__)")
  tar cf - --exclude=warp/bin/warp-clang.so --exclude=__pycache__ --exclude=warp/tests \
    --exclude=warp/examples -C "$sp" warp "warp_lang-$ver.dist-info" | xz -T2 -6 >/tmp/warp.tar.xz
  limit=67108864 margin=${MARGIN:-1000000}
  tree=$(git ls-files -z --cached --others --exclude-standard | du -cb --files0-from=- | tail -n 1 | cut -f1)
  whl=$(du -cb .whl/*.whl | tail -n 1 | cut -f1)
  total=$(stat -c %s /tmp/warp.tar.xz)
  first=$((limit - margin - tree - whl)) rest=$((limit - margin - tree))
  [ "$first" -gt 0 ] || { echo "the tree and wheels leave no room for warp in one call"; exit 1; }
  rm -rf .wp[c-g] && sent=0 i=0 dirs=(.wpc .wpd .wpe .wpf .wpg) names=(aa ab ac ad ae)
  while [ "$sent" -lt "$total" ] && [ $i -lt ${#dirs[@]} ]; do
    size=$rest && [ $i -eq 0 ] && size=$first
    mkdir -p "${dirs[$i]}" && tail -c +$((sent + 1)) /tmp/warp.tar.xz | head -c "$size" >"${dirs[$i]}/part.${names[$i]}"
    sent=$((sent + $(stat -c %s "${dirs[$i]}/part.${names[$i]}"))) i=$((i + 1))
  done
  [ "$sent" -eq "$total" ] || { echo "more than ${#dirs[@]} parts needed"; exit 1; }
  echo "tree $tree, wheels $whl, warp $total bytes in $i parts:"; du -b .wp?/part.*
  exit 0
fi
if [ "${1:-}" = stash ]; then
  mkdir -p /tmp/wp && cp .wp?/part.* /tmp/wp/ && ls -la /tmp/wp
  return 0 2>/dev/null || exit 0
fi
if [ ! -d /tmp/site/warp ]; then
  mkdir -p /tmp/wp && cp .wp?/part.* /tmp/wp/ 2>/dev/null
  cat /tmp/wp/part.* | xz -d | tar xf - -C /tmp/site || echo "warp install failed (every part there?)"
fi
python -c "import warp; warp.init(); print('warp', warp.__version__, warp.get_cuda_device_count(), 'cuda devices')"
