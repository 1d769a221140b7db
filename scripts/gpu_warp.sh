#!/usr/bin/env bash
# Installs warp-lang (MJX's Warp implementation) on the GPU machine, whose carry limit (64 MiB a call)
# is below the wheel's 149 MB. On this machine, once:
#   tar cf - --exclude=warp/bin/warp-clang.so --exclude=__pycache__ -C <site-packages> warp \
#     warp_lang-1.18.0.dist-info | xz -T2 -6 >warp.tar.xz          # 86 MB
#   head -c 40894464 warp.tar.xz >.wpc/part.aa; tail -c +40894465 warp.tar.xz >.wpd/part.ab
# (warp-clang.so is Warp's CPU compiler, optional at import, not needed on a GPU). Part A is sized so
# that call 1 can carry it with .whl and the tree (66 MB of the 67.1 MB allowed); part B with the tree.
# Call 1 (carry .whl .wpc): the usual wheel install into /tmp/site, then `bash scripts/gpu_warp.sh stash`;
# call 2 on the same warm machine (carry .wpd; the wheels are still in /tmp/site): `export
# PYTHONPATH=/tmp/site:$PWD; source scripts/gpu_warp.sh`. The machine is let go after 30 s idle, so
# call 2 must follow at once. Parts are found under any .wp?/ folder.
if [ "${1:-}" = stash ]; then
  mkdir -p /tmp/wp && cp .wp?/part.* /tmp/wp/ && ls -la /tmp/wp
  return 0 2>/dev/null || exit 0
fi
if [ ! -d /tmp/site/warp ]; then
  mkdir -p /tmp/wp && cp .wp?/part.* /tmp/wp/ 2>/dev/null
  cat /tmp/wp/part.* | xz -d | tar xf - -C /tmp/site || echo "warp install failed (both parts there?)"
fi
python -c "import warp; warp.init(); print('warp', warp.__version__, warp.get_cuda_device_count(), 'cuda devices')"
