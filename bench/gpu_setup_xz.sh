#!/usr/bin/env bash
# Variant of gpu_setup.sh: warp-lang travels as its unpacked wheel without warp/tests and
# warp/examples, xz-compressed (102 MB) and split in parts (.whl/x1, .whl/x2, ...; bench/README.md),
# each call carrying one part (with the working tree under the 64 MiB a call may carry) and
# copying it to /tmp/w; the last call carries the last part and .whl/base and runs this.
set -euo pipefail
mkdir -p /tmp/w /tmp/site
for d in .whl/x*; do [ -d "$d" ] && cp -n "$d"/* /tmp/w/ 2>/dev/null || true; done
sum=$(cat /tmp/w/warpxz.part.* | sha256sum | cut -d' ' -f1)
# the parts are rebuilt on each machine that prepares them (bench/README.md), so their checksum
# travels beside them (warpxz.sha256 in the last part's folder)
want=$(cat /tmp/w/warpxz.sha256 2>/dev/null || echo missing)
[ "$sum" = "$want" ] || { echo "warp parts: sha256 $sum, expected $want (warpxz.sha256)" >&2; exit 1; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/base/*.whl
cat /tmp/w/warpxz.part.* | xz -dc -T0 | tar -x -C /tmp/site
PYTHONPATH=/tmp/site python3 -c "import warp; print('warp', warp.__version__)"
