"""Estimated against measured peak memory of training steps and render chunks.

    .venv/bin/python scripts/bench/memory_peaks.py DATA [--case PRESET:RAYS[:group.key=value,...]] ... [--steps 3]

For every case a fresh process trains ``--steps`` steps of PRESET with RAYS rays per step
on DATA and renders one test view, and reports its peak resident memory (VmHWM) beside
mi_nerf.memory's estimate; the process's resident memory before the first step is
subtracted from both so only the step's own memory is compared. The last line printed is a
JSON list of the cases.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, sys
from mi_nerf import backend
backend.use("llvm")
from mi_nerf import config as configuration, memory
from mi_nerf.data import splits
from mi_nerf.training import loop
from mi_nerf.rendering.images import render_view
from mi_nerf.data.rays import RayTable

def resident(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
dataset, preset, rays, steps, overrides = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5:]
config = configuration.resolve(preset, None, [f"sampling.rays_per_step={rays}", "logging.validate_every=0", *overrides])
run = loop.start(loop.load_training_data(dataset), config)
before = resident("VmRSS")
loop.fit(run, until=lambda run: run.step >= steps)
after_training = resident("VmHWM")
split = splits.first_views(splits.load_split(dataset, "test", with_depth=False), 1)
render_view(run.sync_model(), RayTable(split), 0, split.intrinsics, run.plan.render_chunk)
after_render = resident("VmHWM")
print(json.dumps({"preset": preset, "rays": rays, "overrides": overrides, "micro_batches": run.plan.micro_batches,
                  "estimated_step_gb": run.plan.step_bytes / 1e9, "measured_step_gb": (after_training - before) / 1e9,
                  "render_chunk": run.plan.render_chunk,
                  "estimated_render_gb": memory.render_bytes_per_ray(run.config) * run.plan.render_chunk / 1e9,
                  "measured_peak_gb": after_render / 1e9, "measured_before_gb": before / 1e9}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--case", action="append", default=[], metavar="PRESET:RAYS[:OVERRIDES]")
    parser.add_argument("--steps", type=int, default=3)
    arguments = parser.parse_args()
    results = []
    for case in arguments.case or ["cpu:512", "cpu:2048", "fast:1024", "fast:4096"]:
        preset, rays, *rest = case.split(":")
        overrides = rest[0].split(",") if rest else []
        completed = subprocess.run([sys.executable, "-c", CHILD, arguments.data, preset, rays, str(arguments.steps),
                                    *overrides], capture_output=True, text=True)
        if completed.returncode != 0:
            sys.exit(f"case {case} failed: {completed.stderr.strip().splitlines()[-1]}")
        result = json.loads(completed.stdout.strip().splitlines()[-1])
        print(f"{case}: step estimated {result['estimated_step_gb']:.2f} GB, measured {result['measured_step_gb']:.2f} "
              f"GB ({result['micro_batches']} micro-batches); peak with a render chunk of {result['render_chunk']} "
              f"rays {result['measured_peak_gb']:.2f} GB", flush=True)
        results.append(result)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
