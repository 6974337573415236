#!/usr/bin/env bash
# Packs warp-lang for the GPU machine (no index there) into two device calls instead of the
# wheel's three or four: the installed package without its examples and tests, tar'd and
# xz-compressed (about 102 MB for 1.19.0, against the wheel's 142 MB), split into .y1/ and .y2/,
# each with the ~2 MB working tree under the 64 MiB a call carries. On the GPU machine:
#   carry [".y1"]: mkdir -p /tmp/wc && cp .y1/* /tmp/wc/
#   carry [".y2"]: cp .y2/* /tmp/wc/ && mkdir -p /tmp/site && cat /tmp/wc/part_0* | xz -d -T8 | tar x -C /tmp/site
#   then, in that call and every later one on the warm machine: export PYTHONPATH=/tmp/site
# Usage (from anywhere in the checkout): benchmarks/pack_warp.sh [VERSION]   (default 1.19.0)
set -euo pipefail
ver="${1:-1.19.0}"
cd "$(dirname "$0")/.."
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_34_x86_64 --platform manylinux2014_x86_64 \
  -d "$tmp" "warp-lang==$ver"
mkdir "$tmp/x" && (cd "$tmp/x" && python3 -m zipfile -e "$tmp"/warp_lang-*.whl .)
(cd "$tmp/x" && tar cf - --exclude=warp/examples --exclude=warp/tests warp warp_lang-*.dist-info) | xz -T0 -6 > "$tmp/warp.tar.xz"
size=$(stat -c %s "$tmp/warp.tar.xz")
[ "$size" -le 104000000 ] || { echo "warp $ver packs to $size bytes: more than two calls carry"; exit 1; }
rm -rf .y1 .y2 && mkdir -p .y1 .y2
split -b 52000000 -d -a 2 "$tmp/warp.tar.xz" "$tmp/part_"
mv "$tmp/part_00" .y1/ && mv "$tmp/part_01" .y2/
for d in .y1 .y2; do grep -qx "/$d/" .git/info/exclude 2>/dev/null || echo "/$d/" >> .git/info/exclude; done
echo "ready: .y1 .y2 (warp-lang $ver, $size bytes)"
