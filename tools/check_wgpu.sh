#!/bin/bash
# Checks a `--features wgpu` build of wmunit against its CPU backend on one machine:
# serves the same checkpoint with --device wgpu and --device cpu, rolls out the same held-out
# episodes through each, and scores the wgpu videos against the CPU ones (PSNR/SSIM), then resumes
# the same tokenizer checkpoint for two training steps on each backend (the losses should agree).
#
#   cargo build -p wmunit-cli --features wgpu
#   tools/check_wgpu.sh target/debug/wmunit weights/wm-unit-tabletop data/test_humanoid data/test_human OUT
#
# Without a GPU: apt-get install mesa-vulkan-drivers libvulkan1 (a software Vulkan device).
set -euo pipefail
W=$1 CK=$2 DATA=$3 DATA2=$4 OUT=$5
mkdir -p "$OUT"
: "${XDG_RUNTIME_DIR:=$(mktemp -d)}" && export XDG_RUNTIME_DIR
port=50170
for dev in wgpu cpu; do
  port=$((port + 1))
  "$W" serve --checkpoint "$CK" --addr 127.0.0.1:$port --device $dev --max-batch 2 > "$OUT/serve_$dev.log" 2>&1 &
  pid=$!
  for _ in $(seq 1 300); do grep -q "listening" "$OUT/serve_$dev.log" && break; sleep 1; done
  "$W" eval --server http://127.0.0.1:$port --data "$DATA" --episodes 2 --chunks 2 \
      --metrics psnr,ssim --skip-first 1 --keep "$OUT/$dev" --out "$OUT/eval_$dev.json"
  kill -TERM $pid && wait $pid
done
echo "wgpu rollouts scored against the CPU rollouts:"
"$W" eval --pred "$OUT/wgpu/pred" --ref "$OUT/cpu/pred" --metrics psnr,ssim --out "$OUT/wgpu_vs_cpu.json"

rm -rf "$OUT/tok_start"
"$W" train tokenizer --data "$DATA2" --data "$DATA" --out "$OUT/tok_start" --steps 2 --batch 4 --save-every 2
for dev in cpu wgpu; do
  rm -rf "$OUT/tok_$dev" && cp -r "$OUT/tok_start" "$OUT/tok_$dev"
  echo "tokenizer, two steps on $dev:"
  "$W" train tokenizer --data "$DATA2" --data "$DATA" --out "$OUT/tok_$dev" --steps 4 --batch 4 \
      --log-every 1 --save-every 4 --resume --device $dev 2>&1 | grep "^step"
done
