"""Every preset trains two steps on a tiny dataset, writes a run that reloads, and renders
(nerfstudio's method smoke test). Rays per step are capped at 16 and the reloaded model
renders 32 rays, so the 8 x 256 reference presets stay seconds-long; their networks and
samples per ray are the presets' own."""

import json

import drjit as dr
import numpy as np
import pytest

from mi_nerf import cli, config
from mi_nerf.config import presets
from mi_nerf.data import splits
from mi_nerf.data.rays import RayTable
from mi_nerf.training import checkpoint, run_folder

# The reference's 8 x 256 networks take seconds even for two steps.
SLOW_PRESETS = {"seed-double", "seed-single"}


@pytest.mark.parametrize("preset", [pytest.param(name, marks=pytest.mark.slow) if name in SLOW_PRESETS else name
                                    for name in sorted(presets.PRESETS)])
def test_preset_trains_two_steps_and_reloads(sphere_dataset, tmp_path, preset):
    run = tmp_path / preset
    rays = min(16, config.resolve(preset).sampling.rays_per_step)
    assert cli.main(["train", str(sphere_dataset), "--out", str(run), "--preset", preset, "--iters", "2",
                     "--set", f"sampling.rays_per_step={rays}", "--set", "logging.log_every=1",
                     "--set", "logging.validate_every=0"]) == 0
    records = [json.loads(line) for line in (run / run_folder.METRICS).read_text().splitlines()]
    assert [record["step"] for record in records] == [1, 2]
    assert all(np.isfinite(record["loss"]) for record in records)
    model, settings, _ = checkpoint.load_trained_model(run)
    assert settings == config.resolve(preset, None, ["optimisation.iterations=2", f"sampling.rays_per_step={rays}",
                                                     "logging.log_every=1", "logging.validate_every=0"])
    table = RayTable(splits.load_split(sphere_dataset, "test"))
    with dr.suspend_grad():
        rendered = model(table.gather(np.arange(32, dtype=np.uint32))).final
    assert rendered.colour.shape == (3, 32) and np.all(np.isfinite(rendered.colour.numpy()))
    assert np.all(np.isfinite(rendered.median_distance.numpy()))


def test_the_default_preset_is_the_fast_one(sphere_dataset, tmp_path):
    run = tmp_path / "default"
    assert cli.main(["train", str(sphere_dataset), "--out", str(run), "--iters", "1",
                     "--set", "logging.validate_every=0"]) == 0
    stored, _ = run_folder.open_run(run)
    assert stored.field.kind == "hash" and presets.DEFAULT_PRESET == "fast"


def test_help_names_every_preset_with_a_line(capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    text = capsys.readouterr().out
    for name, preset in presets.PRESETS.items():
        assert f"  {name:<12} {preset.description}" in text
