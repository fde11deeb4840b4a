"""The staged pipeline and its ablations: the reference's tables, stages chain, the single
model is copied into coarse and fine."""

import numpy as np
import pytest

from mi_nerf import config
from mi_nerf.studies import reference_pipeline
from mi_nerf.training import loop, run_folder


def test_seed_scale_matches_the_reference_table_2():
    resolved = [reference_pipeline.stage_config("seed", stage, []) for stage in reference_pipeline.SCALES["seed"].stages]
    assert [c.optimisation.iterations for c in resolved] == [10000, 10000, 20000, 30000]
    assert [(c.sampling.samples_coarse, c.sampling.samples_fine) for c in resolved] == [(256, 0), (256, 0), (96, 128), (256, 96)]
    assert [c.optimisation.learning_rate for c in resolved] == [5e-4, 5e-4, 1e-4, 1e-5]
    assert [c.optimisation.lr_decay for c in resolved] == [0.9, 0.9, 0.9, 0.99]
    assert [c.sampling.foreground_weight for c in resolved] == [2.0, 1.0, 1.0, 1.0]
    assert all((c.field.mlp_depth, c.field.width, c.sampling.rays_per_step, c.optimisation.decay_steps)
               == (8, 256, 4096, 1000) for c in resolved)
    assert all((c.field.position_frequencies, c.field.direction_frequencies) == (10, 4) for c in resolved)


def test_seed_scale_ablations_match_the_reference_table_3():
    no_encoding, double = (reference_pipeline.stage_config("seed", stage, []) for stage in reference_pipeline.SCALES["seed"].ablations)
    assert (no_encoding.optimisation.iterations, no_encoding.sampling.samples_coarse,
            no_encoding.sampling.samples_fine) == (20000, 256, 0)
    assert (no_encoding.field.position_frequencies, no_encoding.field.direction_frequencies) == (0, 0)
    assert (double.optimisation.iterations, double.sampling.samples_coarse, double.sampling.samples_fine) == (50000, 96, 128)
    assert (double.field.position_frequencies, double.field.direction_frequencies) == (10, 4)
    assert no_encoding.optimisation.learning_rate == double.optimisation.learning_rate == 5e-4


def test_every_scale_keeps_the_reference_proportions():
    for scale in reference_pipeline.SCALES.values():
        stages = [config.resolve(scale.preset, None, list(stage.overrides)) for stage in scale.stages]
        ablations = [config.resolve(scale.preset, None, list(stage.overrides)) for stage in scale.ablations]
        first = stages[0].optimisation.iterations
        assert [c.optimisation.iterations / first for c in stages] == [1, 1, 2, 3]
        assert [c.optimisation.iterations / first for c in ablations] == [2, 5]
        rates = [c.optimisation.learning_rate / stages[0].optimisation.learning_rate for c in stages]
        assert rates == pytest.approx([1, 1, 0.2, 0.02])


def test_single_model_is_copied_into_coarse_and_fine(sphere_dataset, tmp_path):
    single = config.resolve("tiny", None, ["optimisation.iterations=5", "logging.validate_every=0"])
    run, _ = loop.train_in_folder(sphere_dataset, tmp_path / "single", single, progress=False)
    double = config.resolve("tiny", None, ["optimisation.iterations=5", "sampling.samples_fine=8", "logging.validate_every=0"])
    copied = loop.start(loop.load_training_data(sphere_dataset), double, tmp_path / "single" / run_folder.CHECKPOINT)
    parameters = copied.model.to_numpy()
    stored = np.load(tmp_path / "single" / run_folder.CHECKPOINT)
    for name in run.model.coarse.parameter_shapes():
        np.testing.assert_array_equal(parameters[f"coarse.{name}"], stored[f"parameter/coarse.{name}"])
        np.testing.assert_array_equal(parameters[f"fine.{name}"], stored[f"parameter/coarse.{name}"])
    assert copied.step == 0


@pytest.mark.slow
def test_tiny_pipeline_and_ablations_run_and_chain(sphere_dataset, tmp_path):
    out = tmp_path / "pipeline"
    summaries = reference_pipeline.run(sphere_dataset, out, "tiny", views=1, progress=False)
    ablations = reference_pipeline.run_ablations(sphere_dataset, out, "tiny", views=1, progress=False)
    scale = reference_pipeline.SCALES["tiny"]
    assert [s["stage"] for s in summaries + ablations] == [s.name for s in scale.stages + scale.ablations]
    assert all(np.isfinite(s["psnr"]) and "abs_rel" in s and s["train_seconds"] > 0 for s in summaries + ablations)
    assert [s["iterations"] for s in summaries] == [4, 4, 8, 12]
    assert [s["cumulative_iterations"] for s in summaries] == [4, 8, 16, 28]
    assert summaries[-1]["cumulative_seconds"] == pytest.approx(sum(s["train_seconds"] for s in summaries))
    assert [s["cumulative_iterations"] for s in ablations] == [8, 20]
    # Stage 2 starts from stage 1's final parameters, not from a fresh initialisation.
    first, second = np.load(out / "1-single-augmented" / run_folder.CHECKPOINT), np.load(out / "2-single" / run_folder.CHECKPOINT)
    name = "parameter/coarse.trunk.0.weight"
    change_within_stage = np.abs(second[name] - first[name]).max()
    assert 0 < change_within_stage < 0.5 * np.abs(first[name]).max()
    # The no-encoding ablation's first layer sees the raw 3-vector.
    no_encoding = np.load(out / "no-encoding" / run_folder.CHECKPOINT)
    assert no_encoding[name].shape[1] == 3
    # A rerun reads the scored stages back without training again.
    before = (out / "4-finetune" / run_folder.METRICS).read_text()
    assert reference_pipeline.run(sphere_dataset, out, "tiny", views=1, progress=False) == summaries
    assert (out / "4-finetune" / run_folder.METRICS).read_text() == before
