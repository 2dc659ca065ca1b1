#!/usr/bin/env bash
# Repack warp-lang for the GPU machine in as few carries as fit (the wheel is 149 MB, a call carries 64 MiB with the
# tree): the wheel's files without warp/bin/warp-clang.so (Warp's LLVM CPU compiler, 69 MB, optional in warp's
# runtime and never loaded for CUDA kernels) and without warp/examples, as one xz tarball (84 MB) split into
# .carry1, .carry2 (and .carry3 once the tree has grown), sized so that call 1 (.carry1 .whl .gl .gpu and the tree)
# and each later call (.carryN .gpu and the tree) fits the carry limit. Build .whl, .gl and .gpu first
# (gpu_carry.sh does); what the calls run: gpu_runs.sh's Carry notes.
#   benchmarks/warp_carry.sh .whl-big/warp_lang-1.18.0-py3-none-manylinux_2_28_x86_64.whl
# Rerun it when the tree or .gpu has grown (a database copied into .gpu/results to resume): it prints the room left.
# Sizes are counted as the disk blocks the files take (du without --apparent-size) with 1 MiB to spare: on
# 2026-12-23 the device tool refused .carry2 .gpu with the tree at 66.9 MB of file bytes (67.9 MB of blocks), which
# the byte count of the two-part split had put 0.2 MB under the limit.
set -euo pipefail
whl=$1
limit=$((64 * 1024 * 1024 - 1024 * 1024))
sum_bytes() { du --files0-from=- -cB1 | tail -1 | cut -f1; }  # disk blocks of the NUL-separated files on stdin
bytes() { find "$@" -type f -print0 2>/dev/null | sum_bytes; }
tree=$(git ls-files -z | sum_bytes)
call1=$((tree + $(bytes .whl .gl .gpu)))  # without .carry1
calln=$((tree + $(bytes .gpu)))           # without .carry2, .carry3, ...
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
mkdir "$tmp/files"
unzip -q "$whl" -d "$tmp/files" -x 'warp/bin/warp-clang.so' 'warp/examples/*'
tar -C "$tmp/files" -cf - . | xz -6 -T2 > "$tmp/warp_slim.tar.xz"
total=$(stat -c %s "$tmp/warp_slim.tar.xz")
room1=$((limit - call1 - 8192)) roomn=$((limit - calln - 8192))  # 8 KiB: a part's and its name file's last blocks
if [ "$room1" -le 0 ] || [ "$roomn" -le 0 ]; then
  echo "warp_carry.sh: no room for a part beside the tree ($tree B) and .whl .gl .gpu (call 1: $call1 B) or .gpu" \
       "(later calls: $calln B): carry fewer databases in .gpu" >&2
  exit 1
fi
# n parts: as few as fit (call 1's part beside .whl .gl .gpu, each later one beside .gpu), sized so that every call
# leaves the same room
n=$((1 + (total - room1 + roomn - 1) / roomn)); [ "$n" -lt 2 ] && n=2
spare=$(( (room1 + (n - 1) * roomn - total) / n ))
a=$((room1 - spare)); [ "$a" -lt 1 ] && a=1
b=$(( (total - a + n - 2) / (n - 1) ))
rm -rf .carry[0-9]*
names=(a b c d e f g h)
for i in $(seq 1 "$n"); do
  d=.carry$i; mkdir "$d"; grep -qx "/$d/" .git/info/exclude || echo "/$d/" >> .git/info/exclude
  echo warp_slim.tar.xz > "$d/name"
done
head -c "$a" "$tmp/warp_slim.tar.xz" > .carry1/part-a
for i in $(seq 2 "$n"); do
  dd if="$tmp/warp_slim.tar.xz" of=".carry$i/part-${names[$((i - 1))]}" iflag=skip_bytes,count_bytes \
    skip=$((a + (i - 2) * b)) count="$b" status=none
done
cat .carry*/part-* | cmp - "$tmp/warp_slim.tar.xz"
ls -la .carry[0-9]*
echo "call 1 (.carry1 .whl .gl .gpu, tree) leaves $((room1 - a)) B and each of calls 2-$n (.carryN .gpu, tree)" \
     "$((roomn - b)) B of the $limit B counted here (64 MiB less 1 MiB)"
