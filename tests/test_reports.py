"""The depth and geometry tables end to end at a tiny scale: datasets made, runs trained,
scored with both depth estimators and meshed, the tables hold every row, and reruns reuse
what is done."""

import json

import numpy as np
import pytest

from support import SIX_STEPS, run_script

pytestmark = pytest.mark.slow  # each trains and scores a run in a fresh process


def test_depth_table(tmp_path):
    out = tmp_path / "depth"
    arguments = ["--out", out, "--scenes", "sphere", "--presets", "tiny,surface", "--res", "16", "--views", "4,1,2",
                 "--spp", "4", "--data-root", tmp_path / "data", *SIX_STEPS]
    run_script("reports/depth_table.py", *arguments)
    rows = json.loads((out / "table.json").read_text())["rows"]
    assert [(row["scene"], row["preset"], row["default"]) for row in rows] == [("sphere", "tiny", "expected"),
                                                                              ("sphere", "surface", "surface")]
    for row, estimators in zip(rows, (("expected", "median"), ("surface", "expected", "median"))):
        assert row["steps"] == 6 and row["seconds"] > 0 and ("surface" in row) == (len(estimators) == 3)
        for depth in estimators:
            scores = row[depth]
            assert np.isfinite(scores["psnr"]) and 0 <= scores["opacity_in_mask"] <= 1 and "delta_1.01" in scores
            assert "abs_rel_interior" in scores and "delta_1.01_interior" in scores
            rendered = out / f"sphere-{row['preset']}" / f"test-{depth}" / "render.json"
            assert json.loads(rendered.read_text())["depth"] == depth
    table = (out / "table.md").read_text()
    assert table.count("| sphere | tiny |") == 3 and table.count("| sphere | surface |") == 4
    assert "| sphere | surface | surface |" in table  # the default table names each row's estimator
    assert table.count("| AbsRel inside | δ<1.01 inside |") == 4  # one header a table
    # A rerun trains and renders nothing again.
    stamps = [(out / name / "checkpoint.npz").stat().st_mtime_ns for name in ("sphere-tiny", "sphere-surface")]
    run_script("reports/depth_table.py", *arguments)
    assert [(out / name / "checkpoint.npz").stat().st_mtime_ns for name in ("sphere-tiny", "sphere-surface")] == stamps


def test_geometry_table(tmp_path):
    out = tmp_path / "geometry"
    arguments = ["--out", out, "--scenes", "sphere", "--presets", "tiny", "--res", "16", "--views", "6,1,2",
                 "--eval-views", "1", "--spp", "4", "--resolution", "32", "--surface-points", "20000",
                 "--data-root", tmp_path / "data",
                 "--set", "optimisation.iterations=60", "--set", "logging.validate_every=0"]
    run_script("reports/geometry_table.py", *arguments)
    rows = json.loads((out / "table.json").read_text())["rows"]
    assert len(rows) == 1 and rows[0]["extraction"]["faces"] > 0 and rows[0]["extraction"]["resolution"] == 32
    assert 0 < rows[0]["distance_over_diagonal"]["chamfer_l1"] < 0.2
    assert rows[0]["culled"] and 0 < rows[0]["mesh_samples_scored"] <= rows[0]["mesh_samples"]
    assert rows[0]["steps"] == 60 and rows[0]["depth"] == "expected" and np.isfinite(rows[0]["views"]["psnr"])
    assert (out / "sphere-tiny" / "mesh.ply").exists() and (out / "sphere-tiny" / "mesh.png").exists()
    assert "| sphere | tiny |" in (out / "table.md").read_text()
    assert "| AbsRel inside | δ<1.01 inside |" in (out / "table.md").read_text()
    # A mesh.json scored before mesh-eval culled is scored again on a rerun; a culled one is kept.
    report_path = out / "sphere-tiny" / "mesh.json"
    stale = json.loads(report_path.read_text())
    del stale["culled"]
    report_path.write_text(json.dumps(stale))
    run_script("reports/geometry_table.py", *arguments)
    assert json.loads(report_path.read_text())["culled"] is True
    stamp = report_path.stat().st_mtime_ns
    run_script("reports/geometry_table.py", *arguments)
    assert report_path.stat().st_mtime_ns == stamp
