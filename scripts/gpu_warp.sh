#!/usr/bin/env bash
# Installs warp-lang (MJX's Warp implementation) on the GPU machine, whose carry limit (64 MiB a call,
# the working tree included) is below the wheel's 149 MB. On this machine, in the repo root, once,
# after `bash ../shared/device/fetch-wheels.sh` made .whl/:
#   bash scripts/gpu_warp.sh pack
# packs the installed warp (without warp-clang.so, Warp's CPU compiler, and its tests and examples:
# 82.5 MB of xz for 1.18.0) and splits it so that part A (.wpc/) travels with .whl and the tree, part B
# (.wpd/) with the tree. The split is computed from the tree's size: session 8's fixed 40.9 MB part A
# no longer fit beside session 40's 13.5 MB tree and 17.8 MB of wheels (72.2 MB of the 67.1 MB).
# Call 1 (carry .whl .wpc): the usual wheel install into /tmp/site, then `bash scripts/gpu_warp.sh stash`;
# call 2 on the same warm machine (carry .wpd; the wheels are still in /tmp/site): `export
# PYTHONPATH=/tmp/site:$PWD; source scripts/gpu_warp.sh`. The machine is let go after 30 s idle, so
# call 2 must follow at once. Parts are found under any .wp?/ folder.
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
  a=$((limit - margin - tree - whl))
  b=$((total - a))
  echo "tree $tree, wheels $whl, warp $total bytes: part A $a, part B $b"
  [ $((b + tree + margin)) -le $limit ] || { echo "part B does not fit one call: a third part is needed"; exit 1; }
  rm -rf .wpc .wpd && mkdir -p .wpc .wpd
  head -c "$a" /tmp/warp.tar.xz >.wpc/part.aa && tail -c +$((a + 1)) /tmp/warp.tar.xz >.wpd/part.ab
  exit 0
fi
if [ "${1:-}" = stash ]; then
  mkdir -p /tmp/wp && cp .wp?/part.* /tmp/wp/ && ls -la /tmp/wp
  return 0 2>/dev/null || exit 0
fi
if [ ! -d /tmp/site/warp ]; then
  mkdir -p /tmp/wp && cp .wp?/part.* /tmp/wp/ 2>/dev/null
  cat /tmp/wp/part.* | xz -d | tar xf - -C /tmp/site || echo "warp install failed (both parts there?)"
fi
python -c "import warp; warp.init(); print('warp', warp.__version__, warp.get_cuda_device_count(), 'cuda devices')"
