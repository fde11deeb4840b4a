#!/usr/bin/env bash
# The main job end to end on the built-in default: set up, generate the `blocks` dataset
# (200 px, 100/100/200 views), train the `fast` preset (hash grid + occupancy grid, about
# two to three minutes on 2 cores), render and score all test views (images, and depth against the
# exact ground truth), print a summary. PRESET=cpu trains the classic coarse + fine NeRF.
# Re-running reuses the dataset and resumes (or skips) the finished training.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
scene="${SCENE:-blocks}"
res="${RES:-200}"
preset="${PRESET:-fast}"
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
"$cli" eval "$run" --split test ${TEST_VIEWS:+--views "$TEST_VIEWS"}
echo "demo: dataset in $data, run in $run, test renders and metrics.json in $run/test"
