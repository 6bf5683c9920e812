#!/usr/bin/env bash
# How much a world model's video depends on its actions, compared with its sampling noise.
# From the first frame of each of N held-out episodes, three rollouts on a local server: the
# episode's own actions with seed 0 and with seed 1, and the actions of episode i+OFFSET with
# seed 0. Then PSNR and flow EPE between the generated videos: own(seed 1) vs own(seed 0) is
# the noise floor, other-actions vs own(seed 0) the effect of the actions. A model that follows
# its actions changes its video more with the actions than with the seed.
#
#   tools/action_sensitivity.sh CHECKPOINT DATASET OUT [EPISODES=8] [CHUNKS=6] [OFFSET=20]
#   e.g. tools/action_sensitivity.sh weights/wm-unit-tabletop data/test_humanoid sens_unit
#
# WMUNIT names the binary (default: `wmunit` on PATH); the dataset's embodiment is its robot_type.
# The dataset may be LeRobot v2.x or v3.0: `rollout` reads episodes from the directory.
set -euo pipefail
B=${WMUNIT:-wmunit}
CK=$1; DATA=$2; OUT=$3; N=${4:-8}; CHUNKS=${5:-6}; OFFSET=${6:-20}
PORT=${PORT:-50131}
embodiment=$(sed -n 's/.*"robot_type": *"\([^"]*\)".*/\1/p' "$DATA/meta/info.json")
rm -rf "$OUT"; mkdir -p "$OUT/own0" "$OUT/own1" "$OUT/other"
$B serve --checkpoint "$CK" --addr 127.0.0.1:$PORT --max-batch 8 > "$OUT/serve.log" 2>&1 &
pid=$!
trap 'kill $pid 2>/dev/null || true' EXIT
sleep 6
roll() { # episode-of-frame episode-of-actions seed out
  $B rollout --server http://127.0.0.1:$PORT --obs "$DATA" --obs-episode "$1" \
    --actions "$DATA" --episode "$2" --embodiment "$embodiment" \
    --chunks "$CHUNKS" --seed "$3" --out "$4" > /dev/null
}
for ((i = 0; i < N; i++)); do
  e=$(printf %06d $i)
  roll $i $i 0 "$OUT/own0/ep$e.mp4"
  roll $i $i 1 "$OUT/own1/ep$e.mp4"
  roll $i $((i + OFFSET)) 0 "$OUT/other/ep$e.mp4"
done
$B eval --pred "$OUT/own1" --ref "$OUT/own0" --metrics psnr,epe --skip-first 1 --out "$OUT/seed.json" > "$OUT/seed.txt" 2>&1
$B eval --pred "$OUT/other" --ref "$OUT/own0" --metrics psnr,epe --skip-first 1 --out "$OUT/actions.json" > "$OUT/actions.txt" 2>&1
echo "noise floor (own actions, seed 1 vs seed 0):"; grep -E 'psnr|epe' "$OUT/seed.txt"
echo "actions (episode i+$OFFSET's vs own, seed 0):"; grep -E 'psnr|epe' "$OUT/actions.txt"
