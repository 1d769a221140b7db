#!/usr/bin/env bash
# Installs warp-lang (MJX's Warp implementation) on the GPU machine, whose carry limit (64 MiB a call)
# is below the wheel's 149 MB. On this machine, once:
#   tar cf - --exclude=warp/bin/warp-clang.so --exclude=__pycache__ -C <site-packages> warp \
#     warp_lang-1.18.0.dist-info | xz -T2 -6 | split -b 46m - part.   # -> .wpa/part.aa, .wpb/part.ab
# (warp-clang.so is Warp's CPU compiler, optional at import, not needed on a GPU; 86 MB in all).
# Call 1 (carry .wpa): `bash scripts/gpu_warp.sh stash`; call 2 on the same warm machine (carry .whl .wpb):
# `source scripts/gpu_warp.sh` after the usual wheel install into /tmp/site.
if [ "${1:-}" = stash ]; then
  mkdir -p /tmp/wp && cp .wpa/* /tmp/wp/ && ls -la /tmp/wp
  return 0 2>/dev/null || exit 0
fi
if [ ! -d /tmp/site/warp ]; then
  [ -d .wpb ] && cp .wpb/* /tmp/wp/ 2>/dev/null
  cat /tmp/wp/part.* | xz -d | tar xf - -C /tmp/site || echo "warp install failed (both parts there?)"
fi
python -c "import warp; warp.init(); print('warp', warp.__version__, warp.get_cuda_device_count(), 'cuda devices')"
