"""The samples-per-step rule (mi_nerf.training.batch_size): exact on a constructed history,
within its bounds, logged, and resumed bitwise."""

import json

import numpy as np
import pytest

from mi_nerf import cli, config
from mi_nerf.config import SamplingConfig
from mi_nerf.errors import UserError
from mi_nerf.rendering.culling import bucket_size
from mi_nerf.training import batch_size, run_folder

RULE = SamplingConfig(rays_per_step=100, samples_per_step=4096, min_rays_per_step=64, max_rays_per_step=2048)


def simulate(sampling, samples_per_ray):
    """The rays of each step when step k evaluates samples_per_ray[k] samples per ray, and
    those of the step after the last."""
    recent, drawn = [], []
    for step, per_ray in enumerate(samples_per_ray):
        rays = batch_size.next_rays(sampling, step, recent)
        drawn.append(rays)
        recent = batch_size.remember(recent, rays * per_ray, rays)
    return drawn, batch_size.next_rays(sampling, len(samples_per_ray), recent)


def test_the_rule_is_exact_on_a_constructed_history():
    assert batch_size.RECENT_STEPS == 16
    drawn, after = simulate(RULE, [16] * 24 + [4] * 40 + [1000] * 16)
    # Steps 0-15: rays_per_step. Step 16: 4096 x 1600 / (1600 x 16) = 256 (a bucket size).
    # Step 32: the window holds 8 steps of (256 rays, 4096 samples) and 8 of (256, 1024):
    # round(4096 x 4096 / 40960) = 410, whose bucket is 431. Step 48: only 4 samples a ray
    # in the window, 4096 / 4 = 1024, kept at step 64. Step 80: 4096 / 1000 rounds to 4,
    # raised to the minimum 64.
    assert drawn == [100] * 16 + [256] * 16 + [431] * 16 + [1024] * 32
    assert bucket_size(round(4096 * 4096 / 40960)) == 431
    assert after == 64
    assert batch_size.next_rays(RULE, 16, [(0, 512)] * 16) == 2048  # nothing evaluated: the most rays
    assert batch_size.next_rays(RULE, 17, [(0, 512)] * 16) == 512  # between choices: the step before's
    assert batch_size.next_rays(RULE, 32, [(4096 * 100, 100)]) == 64  # 41 rays, raised to the minimum
    assert batch_size.next_rays(RULE, 32, [(100, 100)]) == 2048  # 4096 rays, lowered to the maximum
    assert batch_size.next_rays(RULE, 40, []) == 100  # resumed from a checkpoint without a history
    fixed = config.replace(config.resolve("tiny"), sampling={"samples_per_step": 0}).sampling
    assert batch_size.next_rays(fixed, 32, [(7, 3)] * 20) == fixed.rays_per_step  # off: today's fixed rule
    assert len(batch_size.remember([(1, 1)] * batch_size.RECENT_STEPS, 5, 2)) == batch_size.RECENT_STEPS


def test_the_rays_stay_within_their_bounds():
    generator = np.random.default_rng(0)
    buckets = {bucket_size(count) for count in range(1, 5000)}
    for _ in range(300):
        steps = int(generator.integers(0, 30))
        rays = generator.integers(1, 3000, steps)
        history = [(int(count * generator.uniform(0, 200)), int(count)) for count in rays]
        chosen = batch_size.next_rays(RULE, 16 * int(generator.integers(0, 4)), history)
        assert RULE.min_rays_per_step <= chosen <= RULE.max_rays_per_step
        assert chosen in buckets | {RULE.rays_per_step, RULE.min_rays_per_step, RULE.max_rays_per_step}


def test_bad_bounds_are_refused():
    with pytest.raises(UserError, match="max_rays_per_step must be at least sampling.min_rays_per_step"):
        config.resolve("tiny", None, ["sampling.min_rays_per_step=512", "sampling.max_rays_per_step=256"])
    with pytest.raises(UserError, match="samples_per_step must be zero or positive"):
        config.resolve("tiny", None, ["sampling.samples_per_step=-1"])


def test_the_memory_plan_sizes_a_step_by_the_most_rays():
    from mi_nerf import memory

    adaptive = config.resolve("tiny", None, ["sampling.samples_per_step=4096", "sampling.max_rays_per_step=8192"])
    assert adaptive.sampling.largest_batch == 8192 and config.resolve("tiny").sampling.largest_batch == 256
    assert memory.plan_for(adaptive, 1000).rays == 8192
    assert "8192 rays" in memory.training_estimate(adaptive, 3, 16, 16, 1).what


# A tiny classic run whose occupancy grid culls, so the samples a ray evaluates change.
ADAPTIVE = ["--preset", "tiny", "--set", "logging.validate_every=0", "--set", "logging.log_every=1",
            "--set", "sampling.grid_resolution=16", "--set", "sampling.grid_warmup=4",
            "--set", "sampling.grid_update_every=2", "--set", "sampling.grid_threshold=0.05",
            "--set", "sampling.samples_per_step=2048", "--set", "sampling.min_rays_per_step=32",
            "--set", "sampling.max_rays_per_step=1024", "--set", "deterministic=true"]


def read_metrics(run):
    return [record for record in run_folder.read_metrics(run) if "loss" in record]


def test_the_metrics_log_has_the_rays_and_samples_the_rule_chose(sphere_dataset, tmp_path):
    run = tmp_path / "run"
    assert cli.main(["train", str(sphere_dataset), "--out", str(run), *ADAPTIVE, "--iters", "40"]) == 0
    records = read_metrics(run)
    assert [record["step"] for record in records] == list(range(1, 41))
    sampling = config.resolve("tiny", None, [item for item in ADAPTIVE[2:] if item != "--set"]).sampling
    recent = []
    for step, record in enumerate(records):
        assert record["rays"] == batch_size.next_rays(sampling, step, recent)
        assert record["samples_per_ray"] == pytest.approx(record["samples"] / record["rays"])
        recent = batch_size.remember(recent, record["samples"], record["rays"])
    assert records[0]["rays"] == 256 and 0 < records[0]["samples"] <= 256 * 16  # rays missing the box: none
    assert records[16]["rays"] != records[15]["rays"]  # culling changed the samples a ray, so the rays


def test_resume_with_the_rule_on_is_bitwise_the_uninterrupted_run(sphere_dataset, tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    settings = [*ADAPTIVE, "--set", "logging.checkpoint_every=20"]
    assert cli.main(["train", str(sphere_dataset), "--out", str(whole), *settings, "--iters", "40"]) == 0
    assert cli.main(["train", str(sphere_dataset), "--out", str(parts), *settings, "--iters", "20"]) == 0
    assert cli.main(["train", str(sphere_dataset), "--out", str(parts), "--resume", "--iters", "40"]) == 0
    uninterrupted, resumed = read_metrics(whole), read_metrics(parts)
    assert [(r["step"], r["rays"], r["samples"], r["loss"]) for r in resumed] == \
           [(r["step"], r["rays"], r["samples"], r["loss"]) for r in uninterrupted]
    # The first resumed step keeps step 16's choice, and step 32 chooses from a window that
    # spans the resume: both come from the checkpoint's history.
    assert resumed[20]["rays"] == resumed[16]["rays"] != 256
    with np.load(whole / run_folder.CHECKPOINT) as first, np.load(parts / run_folder.CHECKPOINT) as second:
        for key in first.files:
            if key.startswith(("parameter/", "grid_", "recent_")):
                np.testing.assert_array_equal(first[key], second[key], err_msg=key)
    assert json.loads((parts / run_folder.CONFIG).read_text())["sampling"]["samples_per_step"] == 2048
