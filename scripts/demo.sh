#!/usr/bin/env bash
# The main job end to end on the built-in default: set up, generate the `blocks` dataset
# (100 px), train the `cpu` preset (about ten minutes on 2 cores), render and score the
# test views (images and depth against the exact ground truth), print a summary.
# Re-running reuses the dataset and resumes (or skips) the finished training.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
scene="${SCENE:-blocks}"
res="${RES:-100}"
preset="${PRESET:-cpu}"
data="data/${scene}${res}"
run="runs/${scene}${res}-${preset}"
cli=.venv/bin/mi-nerf

if [ -f "$data/dataset.json" ]; then
    echo "demo: reusing dataset $data"
else
    "$cli" generate "$scene" --out "$data" --res "$res" --overwrite
fi
if [ -f "$run/checkpoint.npz" ]; then
    "$cli" train "$data" --out "$run" --resume
else
    "$cli" train "$data" --out "$run" --preset "$preset"
fi
"$cli" eval "$run" --split test --views "${TEST_VIEWS:-20}"
echo "demo: dataset in $data, run in $run, test renders and metrics.json in $run/test"
