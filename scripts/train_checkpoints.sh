#!/usr/bin/env bash
# Regenerate the shipped checkpoints: `lpr train` of each model with its config/train/<model>.yaml (simulated data
# only), then copy <model>.pt and its sidecar into checkpoints/. Resumable: run it again after a stop and each
# training continues from OUT/<model>/state.pt. MODELS and OUT may be set in the environment. Each checkpoint is
# the best validated epoch of its run (lpr train keeps it), at most time_budget_min of config/train/<model>.yaml;
# validation runs at the node's yaw_views (config/<model>.yaml), or at the training config's validation_yaw_views and
# then lpr train calibrates the kept checkpoint for the node's count: the sidecar has a threshold for the count the node uses.
set -euo pipefail
cd "$(dirname "$0")/.."
LPR=${LPR:-.venv/bin/lpr}
OUT=${OUT:-train_out}
mkdir -p checkpoints
for model in ${MODELS:-fgf_net gcp_net mmdf ptnet_plt mpoe_net}; do
  echo "== $LPR train --model $model --out $OUT/$model"
  "$LPR" train --model "$model" --out "$OUT/$model" --no-progress
  cp "$OUT/$model/$model.pt" "$OUT/$model/$model.pt.json" checkpoints/
done
