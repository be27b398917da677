#!/usr/bin/env bash
# Training throughput of the demo network, measured side by side in one run: one epoch of
# the demo's world per setting, the settings interleaved ROUNDS times so that a drift of the
# machine's speed hits them alike. Prints each setting's median epoch time and its ratio to
# the first (the training graph as burn differentiates it, one replica of batch 2).
#
#   scripts/train_throughput.sh [DATA] [ROUNDS]     (DATA: a demo world, e.g. D/data)
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-demo/data}
ROUNDS=${2:-2}
BIN=target/release/bdc-occ
[ -x "$BIN" ] || cargo build --release
[ -f "$DATA/synth.json" ] || { echo "no demo world in $DATA (run the demo first, or pass its data folder)" >&2; exit 1; }
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
settings=(
  "burn conv gradient, cpu, batch 2|BDC_TRAIN_CONV=burn|--devices cpu --batch 2"
  "GEMM weight gradient, cpu, batch 2||--devices cpu --batch 2"
  "GEMM weight gradient, cpu:2 (synchronised BN), batch 1 each||--devices cpu:2 --batch 1"
)
declare -A times
for r in $(seq "$ROUNDS"); do
  for s in "${settings[@]}"; do
    IFS='|' read -r name env args <<<"$s"
    rm -rf "$WORK/run"
    start=$(date +%s.%N)
    env $env "$BIN" train --config configs/demo-bdc-t.toml --data "$DATA" --out "$WORK/run" --epochs 1 \
      --lr 2e-3 --warmup-iters 20 --ema-init-updates 0 --lr-schedule cosine $args >/dev/null 2>&1
    end=$(date +%s.%N)
    times[$name]+="$(echo "$end - $start" | bc) "
  done
done
first=""
printf '%-60s %10s %8s\n' "setting" "epoch (s)" "speed-up"
for s in "${settings[@]}"; do
  IFS='|' read -r name _ _ <<<"$s"
  med=$(echo ${times[$name]} | tr ' ' '\n' | sort -n | awk '{a[NR]=$1} END {print (NR%2 ? a[(NR+1)/2] : (a[NR/2]+a[NR/2+1])/2)}')
  [ -n "$first" ] || first=$med
  printf '%-60s %10.1f %7.2fx\n' "$name" "$med" "$(echo "$first / $med" | bc -l)"
done
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
