#!/usr/bin/env bash
# Alternating A/B of decoder benchmark binaries and PyTorch on a noisy host: each round runs
# every binary once (quick mode, one grid and batch, no PyTorch, no burn-module A/B), then
# benches/decoder_torch.py on the same grid and batch, and prints the training step in
# ms/image; the last lines are the best of the rounds and each one's ratio to PyTorch.
#
#   crates/adacrop-model/benches/ab.sh ROUNDS GRID BATCH BINARY...
#   e.g. ab.sh 4 8x11 16 /tmp/bench-old target/release/deps/decoder-<hash>
#
# A binary is what `cargo bench -p adacrop-model --bench decoder --no-run` prints as
# "Executable"; for an older commit, build it from a `git worktree` of that commit and copy it
# away (both builds write the same path).
set -euo pipefail
if [ $# -lt 4 ]; then
  sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
rounds=$1 grid=$2 batch=$3
shift 3
here=$(cd "$(dirname "$0")" && pwd)
key="${grid}_b${batch}"
declare -A best
for r in $(seq 1 "$rounds"); do
  for bin in "$@"; do
    v=$(ADACROP_BENCH_QUICK=1 ADACROP_BENCH_GRID="$grid" ADACROP_BENCH_BATCH="$batch" \
      ADACROP_BENCH_TORCH=0 ADACROP_BENCH_AB=0 "$bin" --bench 2>/dev/null |
      awk -v k="$key" '$1 == k { print $3 }')
    echo "round $r $bin $v"
    best[$bin]=$(echo "${best[$bin]:-inf} $v" | awk '{ print ($1 == "inf" || $2 < $1) ? $2 : $1 }')
  done
  t=$(python3 "$here/decoder_torch.py" --threads 2 --reps 3 --grids "$grid" --batches "$batch" \
    --no-vit 2>/dev/null | awk -v k="decoder_step_$key" '$2 == k { print $3 }')
  echo "round $r torch $t"
  best[torch]=$(echo "${best[torch]:-inf} $t" | awk '{ print ($1 == "inf" || $2 < $1) ? $2 : $1 }')
done
for bin in "$@"; do
  echo "best $key $bin ${best[$bin]} ms/image, / torch $(echo "${best[$bin]} ${best[torch]}" | awk '{ printf "%.2f", $1 / $2 }')"
done
echo "best $key torch ${best[torch]} ms/image"
