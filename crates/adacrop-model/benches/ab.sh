#!/usr/bin/env bash
# Alternating A/B of decoder benchmark binaries and PyTorch on a noisy host: each round runs
# every binary once (quick mode, one grid and batch, no PyTorch, no burn-module A/B) and
# benches/decoder_torch.py on the same grid and batch, in reversed order every other round,
# and prints the training step in ms/image; the last lines are the best of the rounds and
# each one's ratio to PyTorch. ADACROP_BENCH_REPS (default 3) applies to both sides.
#
#   crates/adacrop-model/benches/ab.sh ROUNDS GRID BATCH BINARY...
#   e.g. ab.sh 4 8x11 16 /tmp/bench-old target/release/deps/decoder-<hash>
#
# A binary is what `cargo bench -p adacrop-model --bench decoder --no-run` prints as
# "Executable"; for an older commit, build it from a `git worktree` of that commit and copy it
# away (both builds write the same path).
set -uo pipefail
if [ $# -lt 4 ]; then
  sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
rounds=$1 grid=$2 batch=$3
shift 3
here=$(cd "$(dirname "$0")" && pwd)
reps=${ADACROP_BENCH_REPS:-3}
key="${grid}_b${batch}"
declare -A best
# One reading of `$1` (a binary, or "torch"): its step in ms/image, or a message on stderr.
measure() {
  local out
  if [ "$1" = torch ]; then
    out=$(python3 "$here/decoder_torch.py" --threads 2 --reps "$reps" --grids "$grid" \
      --batches "$batch" --no-vit 2>&1) || { echo "torch failed: ${out##*$'\n'}" >&2; return 1; }
    awk -v k="decoder_step_$key" '$2 == k { print $3 }' <<<"$out"
  else
    out=$(ADACROP_BENCH_QUICK=1 ADACROP_BENCH_GRID="$grid" ADACROP_BENCH_BATCH="$batch" \
      ADACROP_BENCH_TORCH=0 ADACROP_BENCH_AB=0 ADACROP_BENCH_REPS="$reps" "$1" --bench 2>&1) ||
      { echo "$1 failed: ${out##*$'\n'}" >&2; return 1; }
    awk -v k="$key" '$1 == k { print $3 }' <<<"$out"
  fi
}
for r in $(seq 1 "$rounds"); do
  order=("$@" torch)
  if [ $((r % 2)) -eq 0 ]; then
    order=(torch)
    for ((i = $#; i >= 1; i--)); do order+=("${!i}"); done
  fi
  for who in "${order[@]}"; do
    v=$(measure "$who")
    if [ -z "$v" ]; then
      echo "round $r $who: no reading"
      continue
    fi
    echo "round $r $who $v"
    if [ -z "${best[$who]:-}" ] || awk -v a="$v" -v b="${best[$who]}" 'BEGIN { exit !(a < b) }'; then
      best[$who]=$v
    fi
  done
done
for who in "$@" torch; do
  if [ -z "${best[$who]:-}" ]; then
    echo "best $key $who: no reading"
  elif [ "$who" != torch ] && [ -n "${best[torch]:-}" ]; then
    echo "best $key $who ${best[$who]} ms/image, / torch $(awk -v a="${best[$who]}" -v b="${best[torch]}" 'BEGIN { printf "%.2f", a / b }')"
  else
    echo "best $key $who ${best[$who]} ms/image"
  fi
done
