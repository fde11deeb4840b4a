"""scripts/reports/reference_experiments.py end to end at the tiny scale: every model is trained, scored and
drawn, and the report holds the table."""

import json
import shutil

import numpy as np
import pytest

from mi_nerf.studies import reference_pipeline

from support import run_script

pytestmark = pytest.mark.slow  # trains six models in a fresh process, twice


def test_experiments_write_the_report(sphere_dataset, tmp_path):
    shutil.copytree(sphere_dataset, tmp_path / "data" / "sphere16")  # reused, not regenerated
    out = tmp_path / "report"
    arguments = ["--out", out, "--scenes", "sphere", "--res", "16", "--scale", "tiny", "--views", "1",
                 "--validate-every", "4", "--data-root", tmp_path / "data"]
    run_script("reports/reference_experiments.py", *arguments, timeout=300)
    for name in ("report.md", "results.json", "psnr_sphere.png", "grid_sphere.png", "encoding_sphere.png"):
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())["scenes"]["sphere"]
    scale = reference_pipeline.SCALES["tiny"]
    models = results["ablations"] + results["stages"]
    assert [entry["stage"] for entry in models] == [s.name for s in scale.ablations + scale.stages]
    assert all(np.isfinite(entry["psnr"]) and entry["train_seconds"] > 0 for entry in models)
    report = (out / "report.md").read_text()
    assert report.count("| pipeline |") == 4 and report.count("| ablation |") == 2
    assert "| pipeline | + fine-tuned with more samples and a lower rate | 28 |" in report  # cumulative iterations
    assert "DoubleNeRF from scratch" in report and "![images](grid_sphere.png)" in report
    # Each stage logged its validation curve at the requested interval.
    records = [json.loads(line) for line in (out / "runs" / "sphere" / "3-double" / "metrics.jsonl").open()]
    assert [r["step"] for r in records if "val_psnr" in r] == [4, 8]
    # A rerun reuses every scored run and rewrites the same table.
    run_script("reports/reference_experiments.py", *arguments, timeout=300)
    assert json.loads((out / "results.json").read_text())["scenes"]["sphere"] == results
