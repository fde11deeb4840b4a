"""Training end to end at tiny scale: the loss falls, PSNR rises, resume continues exactly."""

import json

import numpy as np
import pytest

from mi_nerf import cli, config
from mi_nerf.errors import UserError
from mi_nerf.training import loop, run_folder


@pytest.fixture(scope="module")
def training_dataset(make_dataset):
    """32x32 `sphere` views: 24 train, 2 val, 2 test."""
    return make_dataset("sphere", 32, 32, (24, 2, 2), spp=16)


def read_metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def trained_run(training_dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "tiny"
    arguments = ["train", str(training_dataset), "--out", str(run), "--preset", "tiny", "--iters", "150",
                 "--set", "logging.validate_every=50", "--set", "sampling.samples_fine=16"]
    assert cli.main(arguments) == 0
    return run


@pytest.mark.slow
def test_loss_falls_and_validation_psnr_rises(trained_run):
    records = read_metrics(trained_run)
    losses = [record["loss"] for record in records if "loss" in record]
    validation = [record["val_psnr"] for record in records if "val_psnr" in record]
    assert np.mean(losses[-3:]) < 0.5 * np.mean(losses[:2])
    assert validation[-1] > validation[0] and validation[-1] > 24.0


@pytest.mark.slow
def test_eval_scores_the_test_split_above_a_bound(trained_run, capsys):
    assert cli.main(["eval", str(trained_run), "--split", "test"]) == 0
    result = json.loads((trained_run / "test" / "metrics.json").read_text())
    assert len(result["views"]) == 2
    assert result["mean"]["psnr"] > 24.0 and result["mean"]["ssim"] > 0.8
    assert result["mean"]["abs_rel"] < 0.2
    from mi_nerf.data import files

    depth = files.read_exr(trained_run / "test" / "r_0_depth.exr", required=("Z", "A"))
    assert depth["Z"].shape == (32, 32) and np.all(np.isfinite(depth["Z"]))
    assert np.all((depth["A"] >= 0) & (depth["A"] <= 1 + 1e-6))
    assert "PSNR" in capsys.readouterr().out


@pytest.mark.slow
def test_render_writes_every_view(trained_run, tmp_path):
    out = tmp_path / "val"
    assert cli.main(["render", str(trained_run), "--split", "val", "--out", str(out), "--chunk", "300"]) == 0
    assert sorted(path.name for path in out.iterdir()) == ["r_0.png", "r_0_depth.exr", "r_1.png", "r_1_depth.exr",
                                                           "render.json"]
    assert json.loads((out / "render.json").read_text())["depth"] == "expected"
    assert cli.main(["render", str(trained_run), "--split", "val", "--views", "1", "--out", str(tmp_path / "one")]) == 0
    assert sorted(path.name for path in (tmp_path / "one").iterdir()) == ["r_0.png", "r_0_depth.exr", "render.json"]


@pytest.mark.slow
def test_median_depth_is_the_surface_where_the_expected_depth_is_not(trained_run, tmp_path):
    # Both estimators through eval; the choice is recorded, and on this briefly trained
    # sphere the median (where transmittance crosses 1/2) is no worse than the mean.
    scores = {}
    for depth in ("expected", "median"):
        out = tmp_path / depth
        assert cli.main(["eval", str(trained_run), "--split", "test", "--out", str(out), "--depth", depth]) == 0
        result = json.loads((out / "metrics.json").read_text())
        assert result["depth"] == depth and json.loads((out / "render.json").read_text())["depth"] == depth
        scores[depth] = result["mean"]
    assert scores["median"]["psnr"] == scores["expected"]["psnr"]  # colour does not depend on the estimator
    assert scores["median"]["abs_rel"] <= scores["expected"]["abs_rel"] * 1.05
    assert 0.5 < scores["median"]["opacity_in_mask"] <= 1.0


@pytest.mark.slow
def test_resume_equals_an_uninterrupted_run(training_dataset, tmp_path):
    settings = ["--preset", "tiny", "--set", "logging.log_every=5", "--set", "logging.checkpoint_every=20",
                "--set", "logging.validate_every=0", "--set", "sampling.samples_fine=8"]
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert cli.main(["train", str(training_dataset), "--out", str(whole), "--iters", "40", *settings]) == 0
    assert cli.main(["train", str(training_dataset), "--out", str(parts), "--iters", "20", *settings]) == 0
    assert cli.main(["train", str(training_dataset), "--out", str(parts), "--resume", "--iters", "40"]) == 0
    uninterrupted, resumed = read_metrics(whole), read_metrics(parts)
    assert [r["step"] for r in resumed] == [r["step"] for r in uninterrupted] == list(range(5, 45, 5))
    seconds = [r["seconds"] for r in resumed]  # training time carries on across the resume
    assert all(later > earlier for earlier, later in zip(seconds, seconds[1:])), seconds
    # Multi-threaded float reductions on the LLVM backend vary in the last bits.
    np.testing.assert_allclose([r["loss"] for r in resumed], [r["loss"] for r in uninterrupted], rtol=1e-4)
    with np.load(whole / run_folder.CHECKPOINT) as first, np.load(parts / run_folder.CHECKPOINT) as second:
        assert int(first["step"]) == int(second["step"]) == 40
        for key in first.files:
            if key.startswith("parameter/"):
                scale = np.abs(first[key]).max()
                assert np.abs(first[key] - second[key]).max() <= 1e-3 * scale, key


@pytest.mark.slow
def test_training_refuses_to_overwrite_a_run(trained_run, training_dataset, capsys):
    assert cli.main(["train", str(training_dataset), "--out", str(trained_run), "--preset", "tiny"]) == 2
    assert "--resume" in capsys.readouterr().err


@pytest.mark.parametrize("overrides, message", [
    (["colour=red"], "unknown config key 'colour'"),
    (["optimisation.iterations=-3"], "iterations must be positive"),
    (["sampling.samples_coarse=0"], "samples_coarse must be positive"),
    (["optimisation.learning_rate=fast"], "learning_rate must be float"),
    (["optimisation.schedule=cosine"], "schedule must be"),
    (["iterations"], "expected group.key=value"),
    (["depth=4"], "did you mean field.mlp_depth?"),
    (["field.levels=4"], "field.levels does not apply to the 'mlp' field"),
    (["sampling.warmup_samples=-1"], "warmup_samples must be zero or positive"),
    (["optimisation.adam_beta_2=1"], r"adam_beta_2 must be in \[0, 1\)"),
    (["optimisation.adam_epsilon=0"], "adam_epsilon must be positive"),
])
def test_bad_config_values_are_refused(overrides, message):
    with pytest.raises(UserError, match=message):
        config.resolve("tiny", None, overrides)


def test_config_file_and_precedence(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text("[sampling]\nrays_per_step = 128\n[optimisation]\nlearning_rate = 1\n")
    resolved = config.resolve("tiny", str(path), ["sampling.rays_per_step=64"])
    assert resolved.sampling.rays_per_step == 64 and resolved.optimisation.learning_rate == 1.0
    assert resolved.field.width == 32
    path.write_text("[field]\nkind = 'hash'\nlevels = 8\n")
    resolved = config.resolve("tiny", str(path), [])
    assert (resolved.field.kind, resolved.field.levels, resolved.field.table_size_log2) == ("hash", 8, 15)
    path.write_text("widht = 3\n")
    with pytest.raises(UserError, match="unknown config key 'widht'"):
        config.resolve(None, str(path), [])
    with pytest.raises(UserError, match="unknown preset 'huge'"):
        config.resolve("huge", None, [])


def test_reference_presets_match_the_report():
    single, double = config.resolve("seed-single"), config.resolve("seed-double")
    for preset in (single, double):
        field = preset.field
        assert (field.mlp_depth, field.width, field.skip_layer, field.direction_width) == (8, 256, 4, 128)
        assert (field.position_frequencies, field.direction_frequencies) == (10, 4)
        optimisation = preset.optimisation
        assert (preset.sampling.rays_per_step, optimisation.learning_rate, optimisation.lr_decay,
                optimisation.decay_steps) == (4096, 5e-4, 0.9, 1000)
    assert (single.sampling.samples_coarse, single.sampling.samples_fine) == (256, 0)
    assert (double.sampling.samples_coarse, double.sampling.samples_fine) == (96, 128)


def test_step_schedule_values():
    settings = config.resolve("seed-single").optimisation
    assert config.learning_rate_at(settings, 999) == pytest.approx(5e-4)
    assert config.learning_rate_at(settings, 1000) == pytest.approx(4.5e-4)
    assert config.learning_rate_at(settings, 2500) == pytest.approx(5e-4 * 0.81)


def test_a_dataset_without_val_views_trains_and_says_so_once(dataset_without_val, tmp_path, capsys):
    assert cli.main(["train", str(dataset_without_val), "--out", str(tmp_path / "run"), "--preset", "tiny",
                     "--iters", "4", "--set", "logging.validate_every=2"]) == 0
    error = capsys.readouterr().err
    assert error.count("warning: no validation") == 1 and "transforms_val.json" in error


@pytest.fixture
def dataset_without_val(training_dataset, tmp_path):
    import shutil

    copy = tmp_path / "data"
    shutil.copytree(training_dataset, copy)
    (copy / "transforms_val.json").unlink()
    return copy


def test_threads_are_set_through_drjit_before_or_after_the_command(training_dataset):
    import drjit as dr

    threads = dr.thread_count()
    try:
        assert cli.main(["--threads", "1", "inspect", str(training_dataset)]) == 0
        assert dr.thread_count() == 1
        assert cli.main(["inspect", str(training_dataset), "--threads", "2"]) == 0
        assert dr.thread_count() == 2
    finally:
        dr.set_thread_count(threads)


def test_adam_takes_the_configured_second_moment_decay_and_epsilon(training_dataset):
    settings = config.resolve("tiny", None, ["optimisation.adam_beta_2=0.99", "optimisation.adam_epsilon=1e-15"])
    run = loop.start(loop.load_training_data(training_dataset), settings)
    assert (run.optimizer.beta_2, run.optimizer.epsilon) == (0.99, 1e-15)
    default = loop.start(loop.load_training_data(training_dataset), config.resolve("tiny", None, []))
    assert (default.optimizer.beta_2, default.optimizer.epsilon) == (0.999, 1e-8)


def test_a_run_resumed_inside_the_grid_warm_up_keeps_its_sample_count_and_equals_the_whole_run(training_dataset,
                                                                                                 tmp_path):
    """Checkpointed at step 4 of a warm-up that ends with the refresh after step 8: the resumed
    run takes the warm-up's 8 samples a ray up to step 8 and 32 after it, as the whole run does."""
    settings = ["--preset", "tiny", "--set", "logging.log_every=1", "--set", "logging.checkpoint_every=4",
                "--set", "logging.validate_every=0", "--set", "sampling.samples_coarse=32",
                "--set", "sampling.grid_resolution=8", "--set", "sampling.grid_warmup=8",
                "--set", "sampling.grid_update_every=4", "--set", "sampling.grid_threshold=0",
                "--set", "sampling.warmup_samples=8"]
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert cli.main(["train", str(training_dataset), "--out", str(whole), "--iters", "12", *settings]) == 0
    assert cli.main(["train", str(training_dataset), "--out", str(parts), "--iters", "4", *settings]) == 0
    assert cli.main(["train", str(training_dataset), "--out", str(parts), "--resume", "--iters", "12"]) == 0
    uninterrupted, resumed = read_metrics(whole), read_metrics(parts)
    assert [r["samples_per_ray"] for r in resumed] == [r["samples_per_ray"] for r in uninterrupted]
    per_ray = [r["samples_per_ray"] for r in uninterrupted]
    assert max(per_ray[:8]) <= 8 < max(per_ray[8:]), per_ray
    np.testing.assert_allclose([r["loss"] for r in resumed], [r["loss"] for r in uninterrupted], rtol=1e-4)
