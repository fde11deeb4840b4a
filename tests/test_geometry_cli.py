"""The geometry commands end to end on a tiny trained run: mesh, mesh-eval, render --path."""

import json

import imageio.v2 as imageio
import numpy as np
import plyfile
import pytest

from mi_nerf import cli
from mi_nerf.geometry import field_functions, mesh
from mi_nerf.training import checkpoint, run_folder


@pytest.fixture(scope="module")
def tiny_run(sphere_dataset, tmp_path_factory):
    """The tiny preset on the 24x16 sphere dataset, with a 16^3 occupancy grid (seconds)."""
    run = tmp_path_factory.mktemp("geometry") / "run"
    assert cli.main(["train", str(sphere_dataset), "--out", str(run), "--preset", "tiny", "--iters", "100",
                     "--set", "sampling.grid_resolution=16", "--set", "sampling.grid_warmup=20", "--set", "sampling.grid_update_every=10",
                     "--set", "logging.validate_every=0"]) == 0
    return run


def one_error_line(capsys, message):
    error = capsys.readouterr().err
    assert error.startswith("error: ") and message in error and error.count("\n") == 1, error


def test_mesh_writes_a_coloured_ply_that_mesh_eval_scores(tiny_run, sphere_dataset, tmp_path, capsys):
    out = tmp_path / "sphere.ply"
    assert cli.main(["mesh", str(tiny_run), "--out", str(out), "--resolution", "32", "--chunk", "4096"]) == 0
    printed = capsys.readouterr().out
    assert "faces" in printed and "marching cubes" in printed
    data = plyfile.PlyData.read(str(out))
    assert data["face"].count > 100 and {"red", "green", "blue"} <= set(data["vertex"].data.dtype.names)
    vertices = np.stack([data["vertex"][axis] for axis in "xyz"], axis=1)
    assert np.all(np.abs(vertices) <= 1.05 + 1e-5), "inside the scene box"
    # 100 steps on three 24x16 views: roughly the sphere, light blue-grey
    assert 0.6 < np.median(np.linalg.norm(vertices, axis=1)) < 1.4
    colours = np.stack([data["vertex"][channel] for channel in ("red", "green", "blue")], axis=1)
    assert 100 < np.median(colours) < 250
    report_path = tmp_path / "scores.json"
    assert cli.main(["mesh-eval", str(out), str(sphere_dataset), "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["mesh_faces"] == data["face"].count and report["ground_truth_points"] == 4000
    assert report["distance_over_diagonal"]["chamfer_l1"] < 0.2
    culled = tmp_path / "culled.ply"
    assert cli.main(["mesh", str(tiny_run), "--out", str(culled), "--resolution", "32", "--cull"]) == 0
    assert "faces no training camera sees culled" in capsys.readouterr().out
    assert 0 < plyfile.PlyData.read(str(culled))["face"].count <= data["face"].count


def test_mesh_with_a_number_threshold_and_bad_requests(tiny_run, tmp_path, capsys):
    out = tmp_path / "m.ply"
    assert cli.main(["mesh", str(tiny_run), "--out", str(out), "--resolution", "16", "--threshold", "1e9"]) == 2
    one_error_line(capsys, "no surface at threshold 1e+09")
    assert not out.exists()
    assert cli.main(["mesh", str(tiny_run), "--out", str(tmp_path / "m.obj")]) == 2
    one_error_line(capsys, "must be a .ply file")
    assert cli.main(["mesh", str(tmp_path), "--out", str(out)]) == 2
    one_error_line(capsys, "not a training run")
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["mesh", str(tiny_run), "--out", str(out), "--threshold", "high"])
    assert exit_info.value.code == 2
    one_error_line(capsys, "expected 'auto' or a positive density")
    assert list(tmp_path.iterdir()) == []


def test_the_adapters_pad_every_field_call_to_one_size(tiny_run):
    model, _, _ = checkpoint.load_trained_model(tiny_run)
    sizes = []
    field = model.coarse
    original = field.density_at

    def recording(points):
        sizes.append(points.shape[1])
        return original(points)

    field.density_at = recording
    points = np.random.default_rng(0).uniform(-1, 1, (2500, 3)).astype(np.float32)
    density = field_functions.density_function(model, chunk=1024)(points)
    assert sizes == [1024, 1024, 1024] and density.shape == (2500,)
    field.density_at = original
    # Other chunk sizes sum the float32 products in another order (BLAS blocking, the route rule):
    # equal to rounding, relative to the largest density.
    np.testing.assert_allclose(density, field_functions.density_function(model, chunk=4096)(points), rtol=1e-5,
                               atol=1e-5 * float(density.max()))
    occupied = field_functions.occupied_function(model, chunk=1024)(points)
    assert occupied.dtype == bool and occupied.shape == (2500,)
    colours = field_functions.colour_function(model, chunk=1024)(points, np.tile([0.0, 0.0, -1.0], (2500, 1)))
    assert colours.shape == (2500, 3) and np.all((colours >= 0) & (colours <= 1))
    density = field_functions.density_function(model)
    points = field_functions.training_half_transmittance_points(model, run_folder.open_run(tiny_run)[1], density)
    assert len(points) > 100 and mesh.auto_threshold(density, points) > 0


def test_render_path_writes_videos_and_resumes(tiny_run, tmp_path, capsys):
    out = tmp_path / "videos" / "orbit.mp4"
    arguments = ["render", str(tiny_run), "--path", "orbit", "--frames", "4", "--out", str(out), "--chunk", "200"]
    assert cli.main(arguments) == 0
    assert "4 rendered" in capsys.readouterr().out
    for path in (out, tmp_path / "videos" / "orbit_depth.mp4"):
        with imageio.get_reader(path, format="FFMPEG") as reader:
            frames = np.stack([frame for frame in reader])
        assert frames.shape == (4, 16, 24, 3)
    assert cli.main(arguments) == 0
    printed = capsys.readouterr().out
    assert "0 rendered" in printed and "4 reused" in printed
    assert cli.main(["render", str(tiny_run), "--path", "spiral", "--frames", "3", "--out", str(tmp_path / "s")]) == 2
    one_error_line(capsys, "--path needs --out FILE.mp4")
    assert cli.main(["render", str(tiny_run), "--path", "spiral", "--frames", "3", "--out", str(out)]) == 2
    one_error_line(capsys, "holds frames of another camera path")
