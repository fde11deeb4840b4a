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
    """The rays of each step when step k evaluates samples_per_ray[k] samples per ray."""
    recent, drawn = [], []
    for per_ray in samples_per_ray:
        rays = batch_size.next_rays(sampling, recent)
        drawn.append(rays)
        recent = batch_size.remember(recent, rays * per_ray, rays)
    return drawn, batch_size.next_rays(sampling, recent)


def test_the_rule_is_exact_on_a_constructed_history():
    drawn, after = simulate(RULE, [16] * 18 + [4] * 17 + [1000])
    # Step 0 has no history: rays_per_step. Then 4096 / 16 = 256 rays (a bucket size). The
    # first step at 4 samples a ray leaves 15 steps of (256 rays, 4096 samples) and one of
    # (256, 1024) in the window: round(4096 x 4096 / 62464) = 269, whose bucket is 305.
    # Once the window holds only 4-sample steps, 4096 / 4 = 1024.
    assert drawn == [100] + [256] * 18 + [305, 305, 305, 363, 363, 431, 431, 512, 512, 609, 725, 725, 862, 862,
                                          1024, 1024, 1024]
    assert bucket_size(round(4096 * 4096 / (15 * 4096 + 1024))) == 305
    assert after == 64  # 1000 samples a ray in the window: 4096 / ~1000 rounds below the minimum
    assert batch_size.next_rays(RULE, [(0, 512)] * 3) == 2048  # nothing evaluated: the most rays
    assert batch_size.next_rays(RULE, [(4096 * 100, 100)]) == 64  # 41 rays, raised to the minimum
    assert batch_size.next_rays(RULE, [(100, 100)]) == 2048  # 4096 rays, lowered to the maximum
    fixed = config.replace(config.resolve("tiny"), sampling={"samples_per_step": 0}).sampling
    assert batch_size.next_rays(fixed, [(7, 3)] * 20) == fixed.rays_per_step  # off: today's fixed rule
    assert len(batch_size.remember([(1, 1)] * batch_size.RECENT_STEPS, 5, 2)) == batch_size.RECENT_STEPS


def test_the_rays_stay_within_their_bounds():
    generator = np.random.default_rng(0)
    buckets = {bucket_size(count) for count in range(1, 5000)}
    for _ in range(300):
        steps = int(generator.integers(0, 30))
        rays = generator.integers(1, 3000, steps)
        history = [(int(count * generator.uniform(0, 200)), int(count)) for count in rays]
        chosen = batch_size.next_rays(RULE, history)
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
    assert cli.main(["train", str(sphere_dataset), "--out", str(run), *ADAPTIVE, "--iters", "12"]) == 0
    records = read_metrics(run)
    assert [record["step"] for record in records] == list(range(1, 13))
    sampling = config.resolve("tiny", None, [item for item in ADAPTIVE[2:] if item != "--set"]).sampling
    recent = []
    for record in records:
        assert record["rays"] == batch_size.next_rays(sampling, recent)
        assert record["samples_per_ray"] == pytest.approx(record["samples"] / record["rays"])
        recent = batch_size.remember(recent, record["samples"], record["rays"])
    assert records[0]["rays"] == 256 and 0 < records[0]["samples"] <= 256 * 16  # rays missing the box: none
    assert len({record["rays"] for record in records}) > 2, records  # the culling changed the rays


def test_resume_with_the_rule_on_is_bitwise_the_uninterrupted_run(sphere_dataset, tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    settings = [*ADAPTIVE, "--set", "logging.checkpoint_every=7"]
    assert cli.main(["train", str(sphere_dataset), "--out", str(whole), *settings, "--iters", "14"]) == 0
    assert cli.main(["train", str(sphere_dataset), "--out", str(parts), *settings, "--iters", "7"]) == 0
    assert cli.main(["train", str(sphere_dataset), "--out", str(parts), "--resume", "--iters", "14"]) == 0
    uninterrupted, resumed = read_metrics(whole), read_metrics(parts)
    assert [(r["step"], r["rays"], r["samples"], r["loss"]) for r in resumed] == \
           [(r["step"], r["rays"], r["samples"], r["loss"]) for r in uninterrupted]
    assert resumed[7]["rays"] != 256  # the first resumed step drew from the checkpoint's history
    with np.load(whole / run_folder.CHECKPOINT) as first, np.load(parts / run_folder.CHECKPOINT) as second:
        for key in first.files:
            if key.startswith(("parameter/", "grid_", "recent_")):
                np.testing.assert_array_equal(first[key], second[key], err_msg=key)
    assert json.loads((parts / run_folder.CONFIG).read_text())["sampling"]["samples_per_step"] == 2048
