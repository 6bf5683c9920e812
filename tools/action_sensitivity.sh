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
set -euo pipefail
B=${WMUNIT:-wmunit}
CK=$1; DATA=$2; OUT=$3; N=${4:-8}; CHUNKS=${5:-6}; OFFSET=${6:-20}
PORT=${PORT:-50131}
# One file per episode is what `rollout --obs/--actions` take here: LeRobot v2.x. A v3.0 dataset
# (the default of `data gen`) packs episodes into shared files; regenerate it with --version v2.1.
if [ ! -d "$DATA/videos/chunk-000" ]; then
  echo "$DATA: expected a LeRobot v2.x dataset (videos/chunk-000/<camera>/episode_*.mp4);" \
    "a v3.0 one can be written as v2.1 with \`wmunit data gen ... --version v2.1\`" >&2
  exit 2
fi
video_dir=$(find "$DATA/videos/chunk-000" -mindepth 1 -maxdepth 1 -type d | head -1)
embodiment=$(sed -n 's/.*"robot_type": *"\([^"]*\)".*/\1/p' "$DATA/meta/info.json")
rm -rf "$OUT"; mkdir -p "$OUT/own0" "$OUT/own1" "$OUT/other"
$B serve --checkpoint "$CK" --addr 127.0.0.1:$PORT --max-batch 8 > "$OUT/serve.log" 2>&1 &
pid=$!
trap 'kill $pid 2>/dev/null || true' EXIT
sleep 6
roll() { # episode-of-frame episode-of-actions seed out
  $B rollout --server http://127.0.0.1:$PORT --obs "$video_dir/episode_$1.mp4" \
    --actions "$DATA/data/chunk-000/episode_$2.parquet" --embodiment "$embodiment" \
    --chunks "$CHUNKS" --seed "$3" --out "$4" > /dev/null
}
for ((i = 0; i < N; i++)); do
  e=$(printf %06d $i); o=$(printf %06d $((i + OFFSET)))
  roll $e $e 0 "$OUT/own0/ep$e.mp4"
  roll $e $e 1 "$OUT/own1/ep$e.mp4"
  roll $e $o 0 "$OUT/other/ep$e.mp4"
done
$B eval --pred "$OUT/own1" --ref "$OUT/own0" --metrics psnr,epe --skip-first 1 --out "$OUT/seed.json" > "$OUT/seed.txt" 2>&1
$B eval --pred "$OUT/other" --ref "$OUT/own0" --metrics psnr,epe --skip-first 1 --out "$OUT/actions.json" > "$OUT/actions.txt" 2>&1
echo "noise floor (own actions, seed 1 vs seed 0):"; grep -E 'psnr|epe' "$OUT/seed.txt"
echo "actions (episode i+$OFFSET's vs own, seed 0):"; grep -E 'psnr|epe' "$OUT/actions.txt"
