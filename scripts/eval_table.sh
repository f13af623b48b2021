#!/usr/bin/env bash
# Regenerate the README's evaluation tables: `lpr eval` of the shipped checkpoints on data no training or checkpoint
# choice saw, with Scan Context, the untrained networks and the input histograms in the same runs (MapClosures too,
# on the sequences), then every run's results.md one after another in OUT/tables.md. Hours on a 2-core CPU (the
# README gives each run's time). A run whose results are in OUT from the same command and the same checkpoints/ is
# not run again, so the script resumes where an interrupted one stopped. Environment: LPR, OUT, MODELS (the LiDAR
# networks), CAMERA_MODELS (those that need images: only the simulated drives have them), THREADS, PARTS (which runs,
# default all: heldout sessions cross_sensor kitti08 camera), EXTRA (more `lpr eval` arguments, e.g.
# `--data-option sim.scans=30` for a quick look; the tables then say so in their command).
set -euo pipefail
cd "$(dirname "$0")/.."
LPR=${LPR:-.venv/bin/lpr}
OUT=${OUT:-eval_out}
MODELS=${MODELS-fgf_net gcp_net mpoe_net ptnet_plt}
CAMERA_MODELS=${CAMERA_MODELS-mmdf}
THREADS=${THREADS:-2}
REAL=${REAL:-../shared/data/real}
PARTS=${PARTS:-heldout sessions cross_sensor kitti08 camera}
read -r -a extra <<< "${EXTRA:-}"
read -r -a models <<< "$MODELS"
read -r -a camera_models <<< "$CAMERA_MODELS"
mkdir -p "$OUT"

run() {  # run NAME ARGS...: one lpr eval into OUT/NAME, skipped where OUT/NAME holds the results of this same command
  local name=$1
  shift
  [[ " $PARTS " == *" $name "* ]] || return 0
  local command="$LPR eval $* --threads $THREADS --no-progress ${extra[*]} --out $OUT/$name"
  local key
  key="$command # checkpoints $(cat checkpoints/*.pt | sha256sum | cut -c1-16)"
  if [ -f "$OUT/$name/results.md" ] && [ "$(cat "$OUT/$name/command.txt" 2>/dev/null)" = "$key" ]; then
    echo "== done before: $command"
    return
  fi
  echo "== $command"
  mkdir -p "$OUT/$name"
  rm -f "$OUT/$name/command.txt"
  "$LPR" eval "$@" --threads "$THREADS" --no-progress "${extra[@]}" --out "$OUT/$name"
  echo "$key" > "$OUT/$name/command.txt"
}

# loop closure on the held-out tour and reverse drive, retrieval on the real KITTI frames, loop closure on hku_mb
run heldout --models "${models[@]}" --data sim:900:hdl64 sim:902:hdl64:reverse \
  "$REAL/kitti_odometry/sequences" "$REAL/sequences/hku_mb.npz"
# retrieval by the PointNetVLAD protocol: a second session of the held-out tour against the first
run sessions --models "${models[@]}" "${camera_models[@]}" --data "sim:900:hdl64+sim:900:hdl64@1700001000" \
  --retrieval-m 25 3 --no-map-closures
# retrieval across sensors: a VLP-16 session of the held-out tour against an HDL-64 one, within 25, 10 and 3 m
run cross_sensor --models "${models[@]}" --data "sim:900:hdl64+sim:900:vlp16@1700001000" --retrieval-m 25 10 3 \
  --no-map-closures
# reverse revisits along KITTI 08's path
run kitti08 --models "${models[@]}" --data "sim:903:hdl64:kitti:$REAL/kitti_odometry/sequences/08/poses.txt" \
  --data-option sim.scans=900 --data-option sim.spacing=2.0 --no-map-closures
# the camera models: simulated drives only (the real sequences have no images)
if [ ${#camera_models[@]} -gt 0 ]; then
  run camera --models "${camera_models[@]}" --data sim:900:hdl64 sim:902:hdl64:reverse --no-map-closures
fi

: > "$OUT/tables.md"
for name in heldout sessions cross_sensor kitti08 camera; do
  if [ -f "$OUT/$name/results.md" ]; then
    cat "$OUT/$name/results.md" >> "$OUT/tables.md"
    echo >> "$OUT/tables.md"
  fi
done
echo "wrote $OUT/tables.md"
