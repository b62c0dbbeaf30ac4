#!/usr/bin/env bash
# Two-call variant of gpu_setup.sh: warp-lang travels as its unpacked wheel without warp/tests and
# warp/examples, xz-compressed (102 MB) and split in two parts (.whl/x1, .whl/x2; bench/README.md).
# Call 1 carries .whl/x1 and copies it to /tmp/w; call 2 carries .whl/x2 and .whl/base and runs this.
set -euo pipefail
mkdir -p /tmp/w /tmp/site
for d in .whl/x1 .whl/x2; do [ -d "$d" ] && cp -n "$d"/* /tmp/w/ 2>/dev/null || true; done
sum=$(cat /tmp/w/warpxz.part.aa /tmp/w/warpxz.part.ab | sha256sum | cut -d' ' -f1)
[ "$sum" = 20a02abe7cc4129d577f027ef1fffea6df4698dd3436b096a054671648626011 ] || { echo "warp parts: bad sha256 $sum" >&2; exit 1; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/base/*.whl
cat /tmp/w/warpxz.part.aa /tmp/w/warpxz.part.ab | xz -dc -T0 | tar -x -C /tmp/site
PYTHONPATH=/tmp/site python3 -c "import warp; print('warp', warp.__version__)"
