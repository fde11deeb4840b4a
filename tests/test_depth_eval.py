"""`mi-nerf depth-eval`: exact metrics on constructed cases, invalid pixels, folder matching, refusals."""

import json
import math

import numpy as np
import pytest

from mi_nerf.data import files
from mi_nerf.evaluation import metrics

from support import run_cli_captured

METRICS = ["abs_rel", "sq_rel", "rmse", "rmse_log", "mae", "delta_1.01", "delta_1.05", "delta_1.25", "abs_rel_interior",
           "delta_1.01_interior", "mask_iou", "opacity_in_mask", "opacity_outside"]
COUNTS = ["mask_pixels", "valid_pixels", "invalid_prediction", "invalid_ground_truth", "invalid_alpha"]


def write_depth(path, z, a):
    files.write_exr(path, {"Z": np.asarray(z, np.float32), "A": np.asarray(a, np.float32)})
    return path


def ground_truth(seed=0, shape=(4, 6)):
    rng = np.random.default_rng(seed)
    z = rng.uniform(1.0, 5.0, shape).astype(np.float32)
    a = np.zeros(shape, np.float32)
    a[:, : shape[1] // 2 + 1] = 1
    return np.where(a > 0, z, 0).astype(np.float32), a


def test_scaled_prediction_gives_abs_rel_and_deltas():
    z, a = ground_truth()
    prediction = (z * np.float32(1.02)).astype(np.float32)
    result = metrics.view_metrics(prediction, a, z, a)
    assert result["abs_rel"] == pytest.approx(0.02, abs=1e-6)
    assert result["rmse_log"] == pytest.approx(math.log(1.02), abs=1e-6)
    assert result["delta_1.01"] == 0.0 and result["delta_1.05"] == 1.0 and result["delta_1.25"] == 1.0
    assert result["mask_iou"] == 1.0 and result["valid_pixels"] == result["mask_pixels"] == int(a.sum())
    # pixels outside the mask do not matter, whatever they hold
    prediction[a == 0] = np.nan
    assert metrics.view_metrics(prediction, a, z, a)["abs_rel"] == pytest.approx(0.02, abs=1e-6)


def test_offset_prediction_gives_mae_and_rmse():
    z, a = ground_truth(1)
    result = metrics.view_metrics(np.where(a > 0, z + 0.1, 0), a, z, a)
    assert result["mae"] == pytest.approx(0.1, abs=1e-6)
    assert result["rmse"] == pytest.approx(0.1, abs=1e-6)


def test_hand_computed_two_by_two():
    g = np.array([[1.0, 2.0], [4.0, 0.0]])
    a = np.array([[1.0, 1.0], [1.0, 0.0]])
    p = np.array([[2.0, 1.0], [4.0, 7.0]])
    result = metrics.view_metrics(p, np.ones_like(a), g, a)
    # errors 1, -1, 0 on g = 1, 2, 4
    assert result["abs_rel"] == pytest.approx((1 + 0.5 + 0) / 3, abs=1e-12)
    assert result["sq_rel"] == pytest.approx((1 / 1 + 1 / 2 + 0) / 3, abs=1e-12)
    assert result["rmse"] == pytest.approx(math.sqrt(2 / 3), abs=1e-12)
    assert result["rmse_log"] == pytest.approx(math.log(2) * math.sqrt(2 / 3), abs=1e-12)
    assert result["mae"] == pytest.approx(2 / 3, abs=1e-12)
    assert result["delta_1.25"] == pytest.approx(1 / 3, abs=1e-12)
    assert result["mask_iou"] == pytest.approx(3 / 4)  # the prediction claims the fourth pixel too


def test_interior_metrics_leave_out_the_pixels_within_two_of_the_silhouette():
    # A 7 x 9 mask on a 9 x 11 image, touching the image's right border: its interior is the
    # pixels 2 or more from a mask edge (rows 3-5, columns 4-10; the image border is no edge).
    g = np.zeros((9, 11))
    a = np.zeros((9, 11))
    a[1:8, 2:11], g[1:8, 2:11] = 1.0, 2.0
    interior = np.zeros((9, 11), bool)
    interior[3:6, 4:11] = True
    assert np.array_equal(metrics.interior_of(a > 0.5), interior)
    p = np.where(a > 0, 2.0, 0.0)
    p[~interior & (a > 0)] = 3.0             # the silhouette band: 50% off
    p[3, 4] = 2.01                           # one interior pixel 0.5% off, still within 1%
    p[4, 5] = np.nan                         # one invalid interior pixel: counted, excluded
    result = metrics.view_metrics(p, a, g, a)
    inner = interior.sum() - 1
    assert result["abs_rel_interior"] == pytest.approx(0.005 / inner, abs=1e-12)
    assert result["delta_1.01_interior"] == 1.0
    band = (a > 0).sum() - interior.sum()
    assert result["abs_rel"] == pytest.approx((0.5 * band + 0.005) / (band + inner), abs=1e-12)
    assert result["delta_1.01"] == pytest.approx(inner / (band + inner), abs=1e-12)
    # a mask too thin for an interior: NaN there, the mask's own metrics still finite
    thin = np.zeros((9, 11))
    thin[4, :] = 1.0
    result = metrics.view_metrics(np.where(thin > 0, 2.0, 0.0), thin, np.where(thin > 0, 2.0, 0.0), thin)
    assert math.isnan(result["abs_rel_interior"]) and result["abs_rel"] == 0.0


def test_nan_mean_leaves_out_missing_metrics_without_a_warning():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert metrics.nan_mean([math.nan, 1.0, 3.0]) == 2.0
        assert math.isnan(metrics.nan_mean([math.nan, math.nan])) and math.isnan(metrics.nan_mean([]))
        assert metrics.nan_mean([math.inf, 1.0]) == math.inf  # an infinite PSNR (identical images) is kept


def test_invalid_predictions_are_counted_and_excluded():
    g = np.full((2, 3), 2.0)
    a = np.ones((2, 3))
    p = np.array([[np.nan, np.inf, -np.inf], [0.0, -1.0, 2.2]])
    result = metrics.view_metrics(p, a, g, a)
    assert (result["mask_pixels"], result["valid_pixels"], result["invalid_prediction"]) == (6, 1, 5)
    assert result["invalid_ground_truth"] == 0
    assert result["abs_rel"] == pytest.approx(0.1, abs=1e-12)
    assert result["mae"] == pytest.approx(0.2, abs=1e-12)
    # everything invalid: NaN metrics, still counted
    result = metrics.view_metrics(np.full((2, 3), np.nan), a, g, a)
    assert result["valid_pixels"] == 0 and result["invalid_prediction"] == 6
    assert all(math.isnan(result[key]) for key in METRICS[:8])


def test_invalid_ground_truth_is_counted_and_excluded():
    g = np.array([[np.nan, np.inf], [0.0, 2.0], [3.0, -1.0]])
    a = np.ones_like(g)
    p = np.array([[1.0, 1.0], [1.0, 2.0], [np.nan, 1.0]])
    result = metrics.view_metrics(p, a, g, a)
    assert result["invalid_ground_truth"] == 4 and result["invalid_prediction"] == 1  # (2, 0) counts twice
    assert result["valid_pixels"] == 1 and result["abs_rel"] == 0.0
    # a NaN alpha is no hit, and counted
    a[0, 0] = np.nan
    result = metrics.view_metrics(p, np.ones_like(g), g, a)
    assert result["invalid_alpha"] == 1 and result["mask_pixels"] == 5 and result["invalid_ground_truth"] == 3


def test_mask_iou_of_half_overlap():
    g = np.full((4, 4), 2.0)
    true_hit = np.zeros((4, 4))
    true_hit[:, :2] = 1  # left half
    predicted_hit = np.zeros((4, 4))
    predicted_hit[:2, :] = 1  # top half
    result = metrics.view_metrics(g, predicted_hit, g, true_hit)
    assert result["mask_iou"] == pytest.approx(4 / 12)
    assert metrics.view_metrics(g, np.zeros((4, 4)), g, np.zeros((4, 4)))["mask_iou"] == 1.0


def test_opacity_in_and_outside_the_mask_by_hand():
    g = np.full((2, 4), 2.0)
    true_hit = np.array([[1, 1, 0, 0], [1, 1, 0, 0]], dtype=float)
    opacity = np.array([[1.0, 0.5, 0.1, 0.0], [0.9, np.nan, 0.3, 0.2]])  # NaN counts as 0
    result = metrics.view_metrics(g, opacity, g, true_hit)
    assert result["opacity_in_mask"] == pytest.approx((1.0 + 0.5 + 0.9 + 0.0) / 4)
    assert result["opacity_outside"] == pytest.approx((0.1 + 0.0 + 0.3 + 0.2) / 4)
    empty = metrics.view_metrics(g, opacity, g, np.zeros((2, 4)))
    assert math.isnan(empty["opacity_in_mask"]) and empty["opacity_outside"] == pytest.approx(3.0 / 8)


def test_mask_both_differs_from_gt(tmp_path, capsys):
    g = np.full((2, 2), 2.0)
    true_hit = np.ones((2, 2))
    p = np.array([[2.0, 3.0], [0.0, 2.2]])
    predicted_hit = np.array([[1.0, 0.2], [0.0, 1.0]])  # the bad (3.0) and the zero pixel are predicted misses
    write_depth(tmp_path / "p.exr", p, predicted_hit)
    write_depth(tmp_path / "g.exr", g, true_hit)
    reports = {}
    for mode in ("gt", "both"):
        out = tmp_path / f"{mode}.json"
        status, _, _ = run_cli_captured(["depth-eval", tmp_path / "p.exr", tmp_path / "g.exr", "--mask", mode,
                                         "--json", out, "--no-plots"], capsys)
        assert status == 0
        reports[mode] = json.loads(out.read_text())
    gt, both = reports["gt"]["views"][0], reports["both"]["views"][0]
    assert (gt["mask_pixels"], gt["valid_pixels"], gt["invalid_prediction"]) == (4, 3, 1)
    assert gt["abs_rel"] == pytest.approx((0 + 0.5 + 0.1) / 3, abs=1e-6)
    assert (both["mask_pixels"], both["valid_pixels"], both["invalid_prediction"]) == (2, 2, 0)
    assert both["abs_rel"] == pytest.approx(0.05, abs=1e-6)
    assert gt["mask_iou"] == both["mask_iou"] == pytest.approx(0.5)
    assert reports["both"]["mask"] == "both"


@pytest.mark.slow
def test_folders_match_naturally_and_json_has_the_keys(tmp_path, capsys):
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir()
    gt.mkdir()
    order = [0, 1, 2, 9, 10, 11]
    for index in order:
        z, a = ground_truth(index)
        write_depth(gt / f"r_{index}_depth.exr", z, a)
        write_depth(pred / f"r_{index}_depth.exr", z * (1 + 0.01 * (index + 1)), a)
    (gt / "r_0.png").write_bytes(b"ignored")
    z, a = ground_truth(0)
    write_depth(gt / "r_5_depth.exr", z, np.zeros_like(a))  # an empty mask ...
    write_depth(pred / "r_5_depth.exr", z, np.zeros_like(a))  # ... and nothing predicted
    out = tmp_path / "out" / "metrics.json"
    status, stdout, _ = run_cli_captured(["depth-eval", pred, gt, "--json", out], capsys)
    assert status == 0
    report = json.loads(out.read_text())
    assert [view["file"] for view in report["views"]] == [f"r_{i}_depth.exr" for i in (0, 1, 2, 5, 9, 10, 11)]
    assert set(report) == {"prediction", "ground_truth", "mask", "mean", "pooled", "empty_views", "notes", "views"}
    assert set(report["mean"]) == set(METRICS + COUNTS + ["views", "views_scored"])
    assert all(set(view) == set(["file"] + METRICS + COUNTS) for view in report["views"])
    assert set(report["pooled"]) == set(METRICS)
    # the empty view: null metrics in strict JSON, listed, left out of the mean
    empty = report["views"][3]
    assert empty["abs_rel"] is None and empty["mask_pixels"] == 0 and empty["mask_iou"] == 1.0
    assert report["empty_views"] == ["r_5_depth.exr"]
    assert (report["mean"]["views"], report["mean"]["views_scored"]) == (7, 6)
    expected = np.mean([0.01 * (i + 1) for i in order])
    assert report["mean"]["abs_rel"] == pytest.approx(expected, abs=1e-6)
    # pooled weighs pixels; every view here has the same mask, so both means agree
    assert report["pooled"]["abs_rel"] == pytest.approx(expected, abs=1e-6)
    assert report["mean"]["valid_pixels"] == 6 * int(a.sum())
    assert "mean (per view)" in stdout and "r_11" in stdout and "without valid pixels" in stdout
    # plots default to the folder of --json
    names = sorted(path.name for path in out.parent.iterdir())
    assert names == sorted(["metrics.json", "error_histogram.png",
                            *(f"r_{i}_abs_rel.png" for i in (0, 1, 2, 5, 9, 10, 11))])
    image = files.read_png(out.parent / "r_0_abs_rel.png")
    assert image.shape[0] > 100 and image.shape[1] > 100


def test_plots_folder_and_many_views_table(tmp_path, capsys):
    z, a = ground_truth()
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir()
    gt.mkdir()
    for index in range(22):
        write_depth(gt / f"r_{index}_depth.exr", z, a)
        p = z * (1.5 if index == 13 else 1.01)
        p[0, 0] = np.nan
        write_depth(pred / f"r_{index}_depth.exr", p, a)
    status, stdout, _ = run_cli_captured(["depth-eval", pred, gt], capsys)
    assert status == 0 and not any(path.suffix == ".png" for path in tmp_path.rglob("*"))
    lines = stdout.splitlines()
    assert "(worst 5 of 22 views by AbsRel)" in stdout
    assert lines[3].startswith("r_13 ")  # the worst view first
    assert "excluded: 22 mask pixel(s) with NaN/inf/<=0 prediction" in stdout
    plots = tmp_path / "plots"
    status, _, _ = run_cli_captured(["depth-eval", pred / "r_13_depth.exr", gt / "r_13_depth.exr", "--plots", plots],
                                    capsys)
    assert status == 0
    assert sorted(path.name for path in plots.iterdir()) == ["error_histogram.png", "r_13_abs_rel.png"]


def assert_refused(capsys, arguments, names, tmp_path):
    out = tmp_path / "refused"
    status, stdout, stderr = run_cli_captured(["depth-eval", *arguments, "--json", out / "metrics.json"], capsys)
    lines = stderr.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("error:"), stderr
    for name in names:
        assert str(name) in lines[0]
    assert not out.exists()


def test_refusals_name_the_file_and_write_nothing(tmp_path, capsys):
    z, a = ground_truth()
    write_depth(tmp_path / "g.exr", z, a)
    write_depth(tmp_path / "small.exr", z[:2, :3], a[:2, :3])
    assert_refused(capsys, [tmp_path / "small.exr", tmp_path / "g.exr"],
                   [tmp_path / "small.exr", tmp_path / "g.exr", "3x2", "6x4"], tmp_path)
    files.write_exr(tmp_path / "z_only.exr", {"Z": z})
    assert_refused(capsys, [tmp_path / "z_only.exr", tmp_path / "g.exr"], [tmp_path / "z_only.exr", "A"], tmp_path)
    assert_refused(capsys, [tmp_path / "nothing.exr", tmp_path / "g.exr"], [tmp_path / "nothing.exr"], tmp_path)
    assert_refused(capsys, [tmp_path, tmp_path / "g.exr"], [tmp_path, "folder"], tmp_path)
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir()
    gt.mkdir()
    for index in (0, 1, 2):
        write_depth(gt / f"r_{index}_depth.exr", z, a)
    for index in (0, 2):
        write_depth(pred / f"r_{index}_depth.exr", z, a)
    assert_refused(capsys, [pred, gt], [pred / "r_1_depth.exr"], tmp_path)
    write_depth(pred / "r_1_depth.exr", z, a)
    write_depth(pred / "r_3_depth.exr", z, a)
    assert_refused(capsys, [pred, gt], [gt / "r_3_depth.exr"], tmp_path)
    (pred / "r_3_depth.exr").unlink()
    write_depth(pred / "r_2_depth.exr", z[:3], a[:3])  # the last view is bad: the first ones are not plotted
    assert_refused(capsys, [pred, gt], [pred / "r_2_depth.exr"], tmp_path)
    assert_refused(capsys, [tmp_path / "empty_a", gt], [tmp_path / "empty_a"], tmp_path)
    (tmp_path / "empty_b").mkdir()
    assert_refused(capsys, [tmp_path / "empty_b", gt], [tmp_path / "empty_b"], tmp_path)


def test_depth_eval_does_not_load_drjit(tmp_path):
    # Scoring depth files needs neither Dr.Jit nor libLLVM: it starts fast and runs anywhere.
    import subprocess
    import sys

    write_depth(tmp_path / "p.exr", np.full((2, 2), 2.1), np.ones((2, 2)))
    write_depth(tmp_path / "g.exr", np.full((2, 2), 2.0), np.ones((2, 2)))
    script = ("import sys; from mi_nerf import cli; "
              f"status = cli.main(['depth-eval', {str(tmp_path / 'p.exr')!r}, {str(tmp_path / 'g.exr')!r}]); "
              "print('loaded drjit:', 'drjit' in sys.modules, 'status:', status)")
    completed = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert "loaded drjit: False status: 0" in completed.stdout, completed.stdout + completed.stderr
