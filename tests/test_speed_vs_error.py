"""The speed-against-error sweep: the Pareto front by hand, and a seconds-long sweep end to end
through scripts/reports/speed_vs_error.py."""

import json

import numpy as np
import pytest

from mi_nerf.evaluation import plots

from support import run_script


def test_pareto_front_keeps_only_undominated_points():
    points = [(3.0, 0.5), (1.0, 2.0), (2.0, 1.0), (2.5, 1.5), (4.0, 0.5), (0.5, 3.0)]
    assert plots.pareto_front(points, lower_is_better=True) == [(0.5, 3.0), (1.0, 2.0), (2.0, 1.0), (3.0, 0.5)]
    psnr = [(1.0, 20.0), (2.0, 19.0), (3.0, 25.0), (3.0, 24.0)]
    assert plots.pareto_front(psnr, lower_is_better=False) == [(1.0, 20.0), (3.0, 25.0)]
    assert plots.pareto_front([], lower_is_better=True) == []


@pytest.mark.slow
def test_a_short_sweep_writes_the_table_and_plots(sphere_dataset, tmp_path):
    out = tmp_path / "sweep"
    run_script("reports/speed_vs_error.py", sphere_dataset, "--out", out, "--variants", "classic,fast", "--minutes", "0.05",
               "--eval-at", "0.02,0.05", "--eval-views", "1", "--set", "sampling.rays_per_step=64",
               "--set", "sampling.samples_coarse=16", "--keep", timeout=300)
    results = json.loads((out / "results.json").read_text())
    assert [r["variant"] for r in results["results"]] == ["classic", "fast"]
    for result in results["results"]:
        times = [point["train_seconds"] for point in result["points"]]
        assert len(times) == 2 and times[0] >= 0.02 * 60 and times[1] >= 0.05 * 60 and times == sorted(times)
        assert all(np.isfinite(point["psnr"]) and point["render_seconds"] > 0 for point in result["points"])
    table = (out / "results.md").read_text()
    assert "| classic |" in table and "| fast |" in table
    assert all((out / "runs" / name / "checkpoint.npz").exists() for name in ("classic", "fast"))
    assert table.count("| fast | ") == 3 and "peak GB" in table  # the summary row and two evaluation points
    assert all(0 < point["peak_memory_gb"] < 24 and 0 <= point["opacity_in_mask"] <= 1
               for result in results["results"] for point in result["points"])
    names = ("psnr_vs_time.png", "error_vs_training_time.png", "error_vs_render_time.png")
    stamps = {name: (out / name).stat().st_mtime_ns for name in names}
    # --plot-only rewrites the report from results.json without training.
    run_script("reports/speed_vs_error.py", sphere_dataset, "--out", out, "--plot-only", timeout=120)
    assert (out / "results.md").read_text() == table
    assert all((out / name).stat().st_mtime_ns >= stamps[name] for name in names)
