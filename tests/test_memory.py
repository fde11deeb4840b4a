"""Memory that is bounded: micro-batches are the same step, the plan splits and refuses, and
the CLI says the estimate and refuses what cannot fit."""

import math

import drjit as dr
import numpy as np
import pytest

from mi_nerf import cli, config, memory
from mi_nerf.backend import Float
from mi_nerf.errors import UserError
from mi_nerf.training import checkpoint, loop, randomness, run_folder, step


def test_sliced_generator_hands_each_micro_batch_its_rays_of_the_whole_draw():
    whole = [dr.rng(seed=7).random(Float, 12 * 3).numpy(), None]
    shared = randomness.SlicedGenerator(dr.rng(seed=7), total_rays=12)
    first, second = shared.view(0, 8), shared.view(8, 4)
    parts = [first.random(Float, 8 * 3).numpy(), second.random(Float, 4 * 3).numpy()]
    np.testing.assert_array_equal(np.concatenate(parts), whole[0])
    # A second call of each micro-batch gets the rays of the whole batch's second draw.
    generator = dr.rng(seed=7)
    generator.random(Float, 12 * 3)
    whole[1] = generator.random(Float, 12 * 5).numpy()
    np.testing.assert_array_equal(np.concatenate([second.random(Float, 4 * 5).numpy(),
                                                  first.random(Float, 8 * 5).numpy()][::-1]), whole[1])
    with pytest.raises(ValueError, match="do not split"):
        first.random(Float, 7)


def test_step_randomness_depends_on_seed_and_step_only():
    assert np.array_equal(randomness.pixels(3, 10).integers(0, 1000, 5), randomness.pixels(3, 10).integers(0, 1000, 5))
    assert not np.array_equal(randomness.pixels(3, 10).random(5), randomness.pixels(3, 11).random(5))
    assert not np.array_equal(randomness.pixels(3, 10).random(5), randomness.grid(3, 10).random(5))
    first = randomness.device(3, 10).random(Float, 6).numpy()
    np.testing.assert_array_equal(randomness.device(3, 10).random(Float, 6).numpy(), first)
    assert not np.array_equal(randomness.device(4, 10).random(Float, 6).numpy(), first)


@pytest.mark.parametrize("overrides", [["sampling.samples_fine=8"], ["field.kind=hash", "field.levels=4",
                                                                     "field.table_size_log2=12"]])
def test_micro_batches_give_the_same_step(sphere_dataset, overrides):
    settings = config.resolve("tiny", None, ["logging.validate_every=0", *overrides])
    training = loop.load_training_data(sphere_dataset)
    whole, split = loop.start(training, settings), loop.start(training, settings)
    batch = loop.draw_batch(whole, 0, settings.sampling.rays_per_step)
    one = step.train_step(whole.model, whole.optimizer, batch, settings, randomness.device(0, 0))
    four = step.train_step(split.model, split.optimizer, batch, settings, randomness.device(0, 0), micro_batch_rays=64)
    assert (one.micro_batches, four.micro_batches) == (1, 4)
    assert one.samples == four.samples
    assert float(four.loss.array[0]) == pytest.approx(float(one.loss.array[0]), rel=1e-5)
    for name in one.terms:
        assert float(four.terms[name].array[0]) == pytest.approx(float(one.terms[name].array[0]), rel=1e-5)
    # Adam's first moment after one step is (1 - beta_1) x the gradient: the summed
    # micro-batch gradients equal the whole batch's.
    moments_one, moments_four = checkpoint.adam_state(whole.optimizer), checkpoint.adam_state(split.optimizer)
    for key, value in moments_one.items():
        if key.startswith("adam_first/"):
            scale = np.abs(value).max()
            assert scale > 0, key
            np.testing.assert_allclose(moments_four[key], value, rtol=1e-4, atol=1e-5 * scale, err_msg=key)


def test_plan_splits_a_large_step_into_equal_micro_batches():
    settings = config.resolve("seed-double", None, ["optimisation.memory_budget_gb=4"])
    plan = memory.plan_for(settings, pixels=16 * 16 * 10, machine_bytes=24e9)
    per_ray = memory.step_bytes_per_ray(settings)
    assert plan.micro_batches > 1 and plan.micro_batch_rays * plan.micro_batches >= 4096
    assert plan.step_bytes <= 4e9 and plan.micro_batch_rays * per_ray == plan.step_bytes
    fewer = plan.micro_batches - 1  # the split is the smallest that fits
    assert math.ceil(4096 / fewer) * per_ray > 4e9
    assert memory.plan_for(config.resolve("tiny"), pixels=100, machine_bytes=24e9).micro_batches == 1
    assert "micro-batches of" in plan.describe() and "budget 4.0 GB" in plan.describe()


def test_plan_refuses_what_cannot_fit():
    with pytest.raises(UserError, match="more than the memory budget of 0.0 GB"):
        memory.plan_for(config.resolve("cpu", None, ["optimisation.memory_budget_gb=0.001"]), 100, 24e9)
    with pytest.raises(UserError, match="this machine has 24.0 GB; train on fewer or smaller images"):
        memory.plan_for(config.resolve("fast"), pixels=800 * 800 * 2000, machine_bytes=24e9)
    auto = config.resolve("fast")
    assert memory.budget(auto) == pytest.approx(0.5 * memory.physical_memory())


def test_render_chunks_follow_the_budget():
    settings = config.resolve("seed-double", None, ["optimisation.memory_budget_gb=1"])
    chunk = memory.render_chunk(settings)
    assert chunk < settings.chunk and chunk * memory.render_bytes_per_ray(settings) <= 1e9
    assert memory.render_chunk(config.resolve("tiny")) == config.resolve("tiny").chunk
    packed = config.resolve("fast", None, ["optimisation.memory_budget_gb=0.5"])  # single field: packed rendering
    chunk = memory.render_chunk(packed)
    assert chunk < packed.chunk
    assert memory.packed_field_bytes(packed) == 0.25e9, "half the budget, below PACKED_FIELD_BYTES"
    assert chunk * memory.render_bytes_per_ray(packed) + memory.packed_field_bytes(packed) <= 0.5e9
    widest = 32  # the grid's 16 levels x 2 features and the 32-wide MLPs
    per_sample = memory.BYTES_PER_FLOAT * memory.FORWARD_FACTOR * (widest + memory.RENDER_FLOATS)
    assert memory.packed_segment_samples(packed) * per_sample <= 0.25e9


def test_training_says_its_memory_and_splits_under_a_small_budget(sphere_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    arguments = ["train", str(sphere_dataset), "--out", str(run), "--preset", "tiny", "--iters", "3",
                 "--set", "logging.validate_every=0", "--set", "optimisation.memory_budget_gb=0.005"]
    assert cli.main(arguments) == 0
    out = capsys.readouterr().out
    assert "memory: about" in out and "2 micro-batches of 128 rays" in out
    assert (run / run_folder.CHECKPOINT).exists()


def test_training_refuses_a_step_that_cannot_fit_without_writing(sphere_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    arguments = ["train", str(sphere_dataset), "--out", str(run), "--preset", "tiny",
                 "--set", "optimisation.memory_budget_gb=0.0002"]
    assert cli.main(arguments) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: a training step of this configuration needs") and error.count("\n") == 1
    assert not run.exists()
