"""What an sdf run gives besides images: the zero level set as a mesh (with normals from grad f)
and surface depth as its default estimator, and the refusals that apply only to it."""

import json

import numpy as np
import pytest

from mi_nerf import config
from mi_nerf.data.splits import SceneBounds
from mi_nerf.geometry import field_functions, mesh
from mi_nerf.model import NeRFModel
from support import assert_refused, run_cli

BOX = np.array([[-1.0, -2.0, 0.0], [1.0, 2.0, 1.0]])  # not a cube: scene and box-normalised units differ


def initial_surface_model():
    """An untrained sdf model over BOX: by its geometric initialisation, f is within ~0.02 of
    |x_n| - 0.5 in box-normalised units, i.e. an ellipsoid of semi-axes (0.5, 1, 0.25) in the scene."""
    settings = config.resolve("surface", None, ["field.levels=4", "field.table_size_log2=10",
                                                "field.finest_resolution=32", "field.hidden_width=64"])
    return NeRFModel(settings, SceneBounds(BOX, 0.1, 10.0))


def test_the_level_set_mesh_of_the_initial_field_is_its_ellipsoid_with_gradient_normals():
    model = initial_surface_model()
    extraction, level = field_functions.model_mesh(model, dataset=None, resolution=48, chunk=4096)
    assert level == 0.0
    vertices, normals = extraction.mesh.vertices, extraction.mesh.normals
    centre, semi_axes = BOX.mean(axis=0), 0.5 * (BOX[1] - BOX[0]) * 0.5
    scaled = (vertices - centre) / semi_axes
    assert np.abs(np.linalg.norm(scaled, axis=1) - 1.0).max() < 0.1
    # The ellipsoid's outward normal is the gradient of |(x - c) / a|: (x - c) / a^2, normalised.
    exact = (vertices - centre) / semi_axes**2
    exact /= np.linalg.norm(exact, axis=1, keepdims=True)
    assert np.median(np.sum(normals * exact, axis=1)) > 0.99 and np.sum(normals * exact, axis=1).min() > 0.9
    assert extraction.mesh.colours.shape == (len(vertices), 3)


def test_a_threshold_is_not_taken_for_a_level_set():
    with pytest.raises(ValueError, match="zero level set"):
        field_functions.model_mesh(initial_surface_model(), None, 16, threshold=1.0)


def test_an_empty_level_set_names_the_signed_distance():
    from mi_nerf.errors import UserError

    def outside(points):
        return -np.ones(len(points))

    with pytest.raises(UserError, match=r"the -f over the box lies in \[-1, -1\]; the field has no surface"):
        mesh.extract_mesh(outside, BOX, 0.0, 8, quantity="-f")


@pytest.mark.slow
def test_an_sdf_run_meshes_at_its_level_set_and_refuses_a_threshold(surface_run, tmp_path, capsys):
    out = tmp_path / "meshes" / "surface.ply"
    assert_refused(capsys, ["mesh", surface_run, "--out", out, "--threshold", "5"], "is an sdf run", tmp_path)
    assert not out.parent.exists()
    assert run_cli(["mesh", surface_run, "--out", out, "--resolution", "24"]) == 0
    assert "zero level set" in capsys.readouterr().out and out.stat().st_size > 0


@pytest.mark.slow
def test_an_sdf_run_scores_surface_depth_by_default_and_records_it(surface_run, tmp_path):
    assert run_cli(["eval", surface_run, "--views", "1", "--out", tmp_path / "default"]) == 0
    assert json.loads((tmp_path / "default" / "metrics.json").read_text())["depth"] == "surface"
    assert json.loads((tmp_path / "default" / "render.json").read_text())["depth"] == "surface"
    assert run_cli(["render", surface_run, "--views", "1", "--depth", "median", "--out", tmp_path / "median"]) == 0
    assert json.loads((tmp_path / "median" / "render.json").read_text())["depth"] == "median"


def test_an_sdf_run_logs_its_learnt_sharpness_and_a_density_run_none(surface_run, trained_run):
    records = [json.loads(line) for line in (surface_run / "metrics.jsonl").read_text().splitlines()]
    steps = [record for record in records if "loss" in record]
    assert [record["step"] for record in steps] == [3, 6]
    with np.load(surface_run / "checkpoint.npz") as checkpoint:
        variable = float(checkpoint["parameter/coarse.sharpness"][0])
    assert steps[-1]["sharpness"] == pytest.approx(np.exp(10.0 * variable), rel=1e-5)
    assert steps[-1]["sharpness"] != pytest.approx(np.exp(3.0), rel=1e-4)  # v was trained away from 0.3
    density_records = [json.loads(line) for line in (trained_run / "metrics.jsonl").read_text().splitlines()]
    assert density_records and not any("sharpness" in record for record in density_records)


def test_surface_depth_is_refused_for_a_density_run(trained_run, tmp_path, capsys):
    assert_refused(capsys, ["eval", trained_run, "--depth", "surface", "--out", tmp_path / "scores"],
                   "surface depth needs an 'sdf' run", tmp_path)
    assert not (tmp_path / "scores").exists()
