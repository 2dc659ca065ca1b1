#!/usr/bin/env bash
# Repack warp-lang for the GPU machine in two carries instead of three (the wheel is 149 MB, a call carries 64 MiB
# with the tree): the wheel's files without warp/bin/warp-clang.so (Warp's LLVM CPU compiler, 69 MB, optional in
# warp's runtime and never loaded for CUDA kernels) and without warp/examples, as one xz tarball (84 MB) split into
# .carry1 and .carry2, sized so that call 1 (.carry1 .whl .gl .gpu and the tree) and call 2 (.carry2 .gpu and the
# tree) each fit the carry limit with the same room to spare. Build .whl, .gl and .gpu first (gpu_carry.sh does);
# what the two calls run: gpu_runs.sh's Carry notes.
#   benchmarks/warp_carry.sh .whl-big/warp_lang-1.18.0-py3-none-manylinux_2_28_x86_64.whl
# Rerun it when the tree or .gpu has grown (a database copied into .gpu/results to resume): it prints the room left.
set -euo pipefail
whl=$1
limit=$((64 * 1024 * 1024))
sum_bytes() { du --files0-from=- -cb | tail -1 | cut -f1; }  # of the NUL-separated files on stdin
bytes() { find "$@" -type f -print0 2>/dev/null | sum_bytes; }
tree=$(git ls-files -z | sum_bytes)
call1=$((tree + $(bytes .whl .gl .gpu)))  # without .carry1
call2=$((tree + $(bytes .gpu)))           # without .carry2
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
mkdir "$tmp/files"
unzip -q "$whl" -d "$tmp/files" -x 'warp/bin/warp-clang.so' 'warp/examples/*'
tar -C "$tmp/files" -cf - . | xz -6 -T2 > "$tmp/warp_slim.tar.xz"
total=$(stat -c %s "$tmp/warp_slim.tar.xz")
spare=$((2 * limit - call1 - call2 - total))
if [ "$spare" -le 0 ]; then
  echo "warp_carry.sh: the tarball ($total B) does not fit two calls beside the tree ($tree B), .whl .gl .gpu" \
       "(call 1: $call1 B) and .gpu (call 2: $call2 B); it is $((-spare)) B over: carry fewer databases in .gpu" >&2
  exit 1
fi
a=$((limit - call1 - spare / 2))
rm -rf .carry1 .carry2 && mkdir .carry1 .carry2
for d in .carry1 .carry2; do grep -qx "/$d/" .git/info/exclude || echo "/$d/" >> .git/info/exclude; done
head -c "$a" "$tmp/warp_slim.tar.xz" > .carry1/part-a
tail -c +$((a + 1)) "$tmp/warp_slim.tar.xz" > .carry2/part-b
echo warp_slim.tar.xz > .carry1/name; cp .carry1/name .carry2/name
ls -la .carry1 .carry2
echo "call 1 (.carry1 .whl .gl .gpu, tree) and call 2 (.carry2 .gpu, tree) each leave $((spare / 2)) B of the" \
     "$limit B carry"
