"""The staged pipeline: stages chain, the single model is copied into coarse and fine."""

import numpy as np

from mi_nerf import config, pipeline, train


def test_seed_scale_matches_the_reference_table():
    stages = pipeline.SCALES["seed"][1]
    resolved = [pipeline.stage_config("seed", stage, []) for stage in stages]
    assert [c.iterations for c in resolved] == [10000, 10000, 20000, 30000]
    assert [(c.samples_coarse, c.samples_fine) for c in resolved] == [(256, 0), (256, 0), (96, 128), (256, 96)]
    assert [c.learning_rate for c in resolved] == [5e-4, 5e-4, 1e-4, 1e-5]
    assert [c.gamma for c in resolved] == [0.9, 0.9, 0.9, 0.99]
    assert [c.foreground_weight for c in resolved] == [2.0, 1.0, 1.0, 1.0]
    assert all((c.depth, c.width, c.rays_per_step, c.step_size) == (8, 256, 4096, 1000) for c in resolved)


def test_single_model_is_copied_into_coarse_and_fine(sphere_dataset, tmp_path):
    single = config.resolve("tiny", None, ["iterations=5", "validate_every=0"])
    trainer = train.Trainer(sphere_dataset, tmp_path / "single", single, progress=False)
    trainer.fit()
    double = config.resolve("tiny", None, ["iterations=5", "samples_fine=8", "validate_every=0"])
    copied = train.Trainer(sphere_dataset, tmp_path / "double", double, progress=False)
    copied.initialise_from(tmp_path / "single" / train.CHECKPOINT)
    parameters = copied.model.to_numpy()
    stored = np.load(tmp_path / "single" / train.CHECKPOINT)
    for name in trainer.model.coarse.parameter_shapes():
        np.testing.assert_array_equal(parameters[f"coarse.{name}"], stored[f"parameter/coarse.{name}"])
        np.testing.assert_array_equal(parameters[f"fine.{name}"], stored[f"parameter/coarse.{name}"])
    assert copied.step == 0


def test_cpu_pipeline_runs_every_stage_at_tiny_scale(sphere_dataset, tmp_path):
    extra = ["depth=2", "width=16", "skip_layer=0", "direction_width=8", "rays_per_step=64", "position_frequencies=2"]
    scale_stages = pipeline.SCALES["cpu"][1]
    shortened = [pipeline.Stage(s.name, s.description, s.overrides + ("iterations=3",)) for s in scale_stages]
    original = pipeline.SCALES["cpu"]
    pipeline.SCALES["cpu"] = (original[0], shortened)
    try:
        summaries = pipeline.run(sphere_dataset, tmp_path / "pipeline", "cpu", extra, views=1, progress=False)
    finally:
        pipeline.SCALES["cpu"] = original
    assert [s["stage"] for s in summaries] == [s.name for s in scale_stages]
    assert all(np.isfinite(s["psnr"]) and "abs_rel" in s for s in summaries)
    for stage in scale_stages:
        assert (tmp_path / "pipeline" / stage.name / "val" / "metrics.json").exists()
