#!/usr/bin/env bash
# Repack warp-lang for the GPU machine in two carries instead of three (the wheel is 149 MB, a call carries 64 MiB):
# the wheel's files without warp/bin/warp-clang.so (Warp's LLVM CPU compiler, 69 MB, optional in warp's runtime
# and never loaded for CUDA kernels) and without warp/examples, as one xz tarball (84 MB) split into .carry1
# (58 MB) and .carry2 (the rest). Call 1 copies .carry1/* to /tmp/parts; call 2 carries .carry2 with .whl, .gpu,
# .gl and runs `benchmarks/gpu_runs.sh warp ...`, which unpacks the tarball into /tmp/site.
#   benchmarks/warp_carry.sh .whl-big/warp_lang-1.18.0-py3-none-manylinux_2_28_x86_64.whl
set -euo pipefail
whl=$1
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
mkdir "$tmp/files"
unzip -q "$whl" -d "$tmp/files" -x 'warp/bin/warp-clang.so' 'warp/examples/*'
tar -C "$tmp/files" -cf - . | xz -6 -T2 > "$tmp/warp_slim.tar.xz"
rm -rf .carry1 .carry2 && mkdir .carry1 .carry2
for d in .carry1 .carry2; do grep -qx "/$d/" .git/info/exclude || echo "/$d/" >> .git/info/exclude; done
head -c 58000000 "$tmp/warp_slim.tar.xz" > .carry1/part-a
tail -c +58000001 "$tmp/warp_slim.tar.xz" > .carry2/part-b
echo warp_slim.tar.xz > .carry1/name; cp .carry1/name .carry2/name
ls -la .carry1 .carry2
