#!/usr/bin/env bash
# warp-lang for a GPU machine without network access, small enough to carry: downloads the pinned
# Linux x86-64 wheel (Python 3.12), keeps the `warp` package without its CPU compiler
# (bin/warp-clang.so: the GPU path compiles through NVRTC, inside bin/warp.so), tests and examples,
# and writes it as an xz-compressed tar split into parts of at most PART_BYTES (default 58 MB).
#   bash scripts/pack-warp.sh OUTDIR [PART_BYTES]
# Unpack there with: cat OUTDIR/warp.tar.xz.part* | xz -d | tar x -C /tmp/site
# (or WARP_TAR="OUTDIR/warp.tar.xz.part*" for scripts/gpu_benchmarks.sh).
set -euo pipefail
out=${1:?usage: pack-warp.sh OUTDIR [PART_BYTES]}
part=${2:-58000000}
version=$(sed -n 's/.*"warp-lang==\([0-9.]*\)".*/\1/p' "$(dirname "$0")/../pyproject.toml" | head -1)
[ -n "$version" ] || { echo "pack-warp.sh: no warp-lang pin in pyproject.toml" >&2; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_34_x86_64 -d "$work" "warp-lang==$version"
(cd "$work" && python3 -m zipfile -e warp_lang-*.whl pkg)
rm -rf "$work/pkg/warp/bin/warp-clang.so" "$work/pkg/warp/tests" "$work/pkg/warp/examples"
mkdir -p "$out"
rm -f "$out"/warp.tar.xz.part*
(cd "$work/pkg" && tar cf - warp warp_lang-*.dist-info) | xz -T0 -9 | split -b "$part" -d - "$out/warp.tar.xz.part"
ls -l "$out"/warp.tar.xz.part*
