#!/usr/bin/env bash
# .warp/: warp-lang's wheel in parts small enough for a device call each (benchmarks/NOTES.md 23).
#   bash benchmarks/warp_parts.sh          # then, on one warm GPU machine, in consecutive calls:
#   carry .whl and .warp/rest: bash benchmarks/gpu.sh parts
#   carry .warp/p0 and .warp/p1: bash benchmarks/gpu.sh parts
#   carry .warp/p2 and .warp/p3: bash benchmarks/gpu.sh warp   (assembles warp-lang, then measures)
# The wheel is the version MJX 3.17 pins (mujoco-mjx[warp]); MJX carries mujoco_warp itself. Its
# warp.so (298 MB) goes xz-compressed in four parts; the rest without examples, tests and the CPU
# compiler (warp-clang.so: Warp runs without it on a GPU).
set -eu
WARP_VERSION=${WARP_VERSION:-1.18.0}
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 -d "$tmp" "warp-lang==$WARP_VERSION"
(cd "$tmp" && python3 -m zipfile -e warp_lang-*.whl x)
rm -rf .warp && mkdir -p .warp/rest
xz -T0 -6 -c "$tmp/x/warp/bin/warp.so" > "$tmp/warp.so.xz"
split -n 4 -d "$tmp/warp.so.xz" "$tmp/warp.so.xz.part"
for i in 0 1 2 3; do mkdir -p ".warp/p$i"; mv "$tmp/warp.so.xz.part0$i" ".warp/p$i/"; done
tar --exclude='warp/bin/warp.so' --exclude='warp/bin/warp-clang.so' --exclude='warp/examples' \
  --exclude='warp/tests' -cJf .warp/rest/warp_rest.tar.xz -C "$tmp/x" warp "warp_lang-$WARP_VERSION.dist-info"
du -sh .warp/*
