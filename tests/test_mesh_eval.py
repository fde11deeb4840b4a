"""Mesh scoring: hand-computed Chamfer and F-scores, normals, sampling, the command."""

import json

import numpy as np
import pytest

from mi_nerf import cli
from mi_nerf.data import files, surface
from mi_nerf.evaluation import mesh_eval
from mi_nerf.geometry import mesh, ply, visibility

UP = np.array([0.0, 0.0, 1.0])


def test_metrics_of_constructed_point_sets_equal_the_hand_computed_values():
    """Truth on the x axis at 0, 1, 2, 3 (seen) and (10, 0, 0.5) (unseen); the mesh samples
    at (0, 0.1, 0), (1, 0, 0) and (10, 0, 0).

    accuracy: 0.1, 0, 0.5 (to the unseen point) -> 0.2; completeness over the seen truth:
    0.1, 0, 1, 2 -> 0.775; Chamfer-L1 0.4875. Diagonal 30: tau 0.15 and 0.3, precision 2/3
    at both, recall 2/4, F = 2 (2/3)(1/2) / (2/3 + 1/2) = 4/7. Normals: the mesh's are up,
    down (flipped) and along x; the truth's all up: 1, 1, 0 -> 2/3 one way, 1 the other, 5/6.
    """
    truth = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0.5]])
    seen = np.array([True, True, True, True, False])
    predicted = np.array([[0.0, 0.1, 0], [1, 0, 0], [10, 0, 0]])
    predicted_normals = np.array([[0.0, 0, 1], [0, 0, -1], [1, 0, 0]])
    metrics, to_truth = mesh_eval.point_metrics(predicted, predicted_normals, truth, np.tile(UP, (5, 1)), seen, 30.0)
    np.testing.assert_allclose(to_truth, [0.1, 0.0, 0.5])
    distance = metrics["distance"]
    np.testing.assert_allclose([distance["accuracy"], distance["completeness"], distance["chamfer_l1"]],
                               [0.2, 0.775, 0.4875])
    np.testing.assert_allclose(metrics["distance_over_diagonal"]["chamfer_l1"], 0.4875 / 30.0)
    for key, tau in (("0.005", 0.15), ("0.01", 0.3)):
        scores = metrics["f_score"][key]
        np.testing.assert_allclose([scores["tau"], scores["precision"], scores["recall"], scores["f_score"]],
                                   [tau, 2 / 3, 0.5, 4 / 7])
    np.testing.assert_allclose(metrics["normal_consistency"], 5 / 6)
    np.testing.assert_allclose(list(metrics["normal_consistency_parts"].values()), [2 / 3, 1.0])


def test_identical_point_sets_score_exactly_zero_and_f_one_even_with_flipped_normals():
    points = np.random.default_rng(0).normal(size=(500, 3))
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    metrics, _ = mesh_eval.point_metrics(points, -normals, points, normals, np.ones(500, bool), 2.0)
    assert metrics["distance"] == {"accuracy": 0.0, "completeness": 0.0, "chamfer_l1": 0.0}
    assert all(scores["f_score"] == 1.0 for scores in metrics["f_score"].values())
    np.testing.assert_allclose(metrics["normal_consistency"], 1.0)
    perpendicular = np.cross(normals, np.eye(3)[np.argmin(np.abs(normals), axis=1)])
    metrics, _ = mesh_eval.point_metrics(points, perpendicular, points, normals, np.ones(500, bool), 2.0)
    np.testing.assert_allclose(metrics["normal_consistency"], 0.0, atol=1e-12)


def test_mesh_samples_are_uniform_by_area_and_lie_on_their_faces():
    """Two triangles of areas 1/2 and 3/2 in the z = 0 plane: a quarter of the points on the first."""
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [3, 1, 0]], np.float32)
    two = mesh.Mesh(vertices, np.array([[0, 1, 2], [1, 3, 4]], np.int32), np.zeros_like(vertices))
    np.testing.assert_allclose(mesh_eval.triangle_areas(two), [0.5, 1.0])
    count = 40_000
    points, normals = mesh_eval.sample_mesh(two, count, np.random.default_rng(0))
    first = (points[:, 0] + points[:, 1] <= 1.0) & (points[:, 0] <= 1.0)
    expected = 0.5 / 1.5
    assert abs(first.mean() - expected) < 4 * np.sqrt(expected * (1 - expected) / count)
    np.testing.assert_array_equal(points[:, 2], 0.0)
    np.testing.assert_allclose(np.abs(normals), np.tile(UP, (count, 1)))
    # Uniform within the first triangle: the share below x + y = 1/2 is its area share, 1/4.
    inner = (points[first, 0] + points[first, 1] < 0.5).mean()
    assert abs(inner - 0.25) < 4 * np.sqrt(0.25 * 0.75 / first.sum())


@pytest.fixture(scope="module")
def sphere_truth(tmp_path_factory):
    """A dataset folder with only what mesh-eval reads: dataset.json, 12 training cameras on
    the upper hemisphere at distance 4 (transforms_train.json and one 16 px image for the
    size) and 100,000 points on the unit sphere, flagged seen by those cameras."""
    from mi_nerf import backend
    from mi_nerf.data import cameras

    folder = tmp_path_factory.mktemp("truth")
    files.write_json(folder / "dataset.json", {"bounding_box": [[-1.5] * 3, [1.5] * 3], "up_axis": "z"})
    poses = cameras.hemisphere_poses(12, np.zeros(3), 4.0, "z", np.random.default_rng(2))
    files.write_json(folder / "transforms_train.json", {
        "camera_angle_x": 0.8, "frames": [{"file_path": f"./train/r_{index}", "transform_matrix": pose.tolist()}
                                          for index, pose in enumerate(poses)]})
    (folder / "train").mkdir()
    files.write_png(folder / "train" / "r_0.png", np.ones((16, 16, 4), np.float32))
    points = np.random.default_rng(1).normal(size=(100_000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    unit_sphere = backend.mitsuba().load_dict({"type": "scene", "sphere": {"type": "sphere"}})
    seen = surface.seen_by_cameras(unit_sphere, points, poses, cameras.Intrinsics.from_fov_x(16, 16, 0.8))
    surface.write(folder / surface.SURFACE_FILE, surface.SurfaceSamples(points, points, seen))
    return folder


def sphere_mesh(tmp_path, radius):
    def density(points):
        return np.maximum(0.0, 2.0 - np.linalg.norm(points, axis=1))

    result = mesh.extract_mesh(density, [[-1.5] * 3, [1.5] * 3], 2.0 - radius, resolution=64)
    path = tmp_path / f"sphere_{radius}.ply"
    ply.write(path, result.mesh)
    return path


@pytest.mark.slow
def test_mesh_eval_of_the_true_sphere_and_of_a_larger_one(sphere_truth, tmp_path, capsys):
    out = tmp_path / "scores" / "mesh.json"
    picture = tmp_path / "scores" / "mesh.png"
    assert cli.main(["mesh-eval", str(sphere_mesh(tmp_path, 1.0)), str(sphere_truth), "--json", str(out),
                     "--picture", str(picture)]) == 0
    report = json.loads(out.read_text(), parse_constant=lambda name: pytest.fail(f"non-strict JSON {name}"))
    assert report["ground_truth_points"] == 100_000 and report["mesh_samples"] == 100_000
    assert report["ground_truth_seen"] == int(np.count_nonzero(surface.read(sphere_truth / "surface.npz").seen))
    # The sampling floor: the mean distance to the nearest of n random points per unit area is
    # 0.5 / sqrt(n), here 0.5 / sqrt(100000 / (4 pi)) = 0.00560.
    assert abs(report["distance"]["chamfer_l1"] - 0.5 / np.sqrt(100_000 / (4 * np.pi))) < 5e-4
    assert report["f_score"]["0.005"]["f_score"] > 0.99 and report["normal_consistency"] > 0.99
    assert "F-score" in capsys.readouterr().out
    image = files.read_png(picture)
    assert image.shape[0] > 300 and image[..., :3].std() > 0.05
    # Radius 1.1: every distance is 0.1 (plus the sampling floor), above both taus (0.026, 0.052).
    larger = mesh_eval.run(sphere_mesh(tmp_path, 1.1), sphere_truth, samples=50_000)
    for key in ("accuracy", "completeness", "chamfer_l1"):
        assert 0.099 < larger["distance"][key] < 0.103
    np.testing.assert_allclose(larger["distance_over_diagonal"]["accuracy"],
                               larger["distance"]["accuracy"] / (3.0 * np.sqrt(3.0)))
    assert larger["f_score"]["0.01"]["f_score"] == 0.0


def write_empty_mesh(path):
    ply.write(path, mesh.Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)))


@pytest.mark.parametrize("case, message", [
    ("missing mesh", "mesh file not found"),
    ("corrupt mesh", "not a PLY file"),
    ("empty mesh", "the mesh is empty"),
    ("no surface.npz", "surface.npz: file not found; regenerate the dataset with mi-nerf generate"),
    ("no dataset.json", "no dataset.json with a bounding_box"),
    ("no training cameras", "no transforms_train.json or transforms.json"),
    ("json is a folder", "is a folder; --json needs a file name"),
])
def test_mesh_eval_refuses_bad_inputs_in_one_line_and_writes_nothing(sphere_truth, tmp_path, capsys, case, message):
    import shutil

    good = sphere_mesh(tmp_path, 1.0)
    dataset = tmp_path / "dataset"
    shutil.copytree(sphere_truth, dataset)
    arguments = {"mesh": good, "data": dataset, "json": tmp_path / "out" / "mesh.json"}
    if case == "missing mesh":
        arguments["mesh"] = tmp_path / "absent.ply"
    elif case == "corrupt mesh":
        arguments["mesh"] = tmp_path / "corrupt.ply"
        arguments["mesh"].write_bytes(b"\x00\x01garbage")
    elif case == "empty mesh":
        arguments["mesh"] = tmp_path / "empty.ply"
        write_empty_mesh(arguments["mesh"])
    elif case == "no surface.npz":
        (dataset / "surface.npz").unlink()
    elif case == "no dataset.json":
        (dataset / "dataset.json").unlink()
    elif case == "no training cameras":
        (dataset / "transforms_train.json").unlink()
    else:
        arguments["json"] = tmp_path
    capsys.readouterr()
    assert cli.main(["mesh-eval", str(arguments["mesh"]), str(arguments["data"]), "--json", str(arguments["json"]),
                     "--picture", str(tmp_path / "out" / "mesh.png")]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and message in error and error.count("\n") == 1, error
    assert not (tmp_path / "out").exists()


def merged(first: mesh.Mesh, second: mesh.Mesh) -> mesh.Mesh:
    """One mesh with the faces of both."""
    return mesh.Mesh(np.concatenate([first.vertices, second.vertices]),
                     np.concatenate([first.faces, second.faces + len(first.vertices)]),
                     np.concatenate([first.normals, second.normals]))


@pytest.mark.slow
def test_culling_leaves_out_an_interior_sheet_no_camera_sees(sphere_truth, tmp_path):
    """The true sphere plus a concentric sphere of radius 1/2 inside it, as marching cubes
    makes of a field's unconstrained interior. Culled, the inner sheet is hidden by the outer
    one and the scores are those of the true sphere alone. Not culled, the inner sheet holds
    (1/2)^2 / (1 + (1/2)^2) = 1/5 of the area, every one of its points 1/2 from the truth:
    accuracy 1/5 * 1/2 = 0.1 above the sampling floor, precision capped at 4/5."""
    outer, inner = (ply.read(sphere_mesh(tmp_path, radius)) for radius in (1.0, 0.5))
    both = tmp_path / "both.ply"
    ply.write(both, merged(outer, inner))
    alone = mesh_eval.run(sphere_mesh(tmp_path, 1.0), sphere_truth, samples=50_000)
    culled = mesh_eval.run(both, sphere_truth, samples=50_000)
    assert culled["culled"] and culled["mesh_samples"] == 50_000
    assert abs(1.0 - alone["mesh_area"] / culled["mesh_area"] - 0.2) < 0.01
    # The camera-facing part of the outer sphere only: fewer than 4/5 of the samples, more than a third.
    assert 0.33 * 50_000 < culled["mesh_samples_scored"] < 0.8 * 50_000
    assert culled["distance"]["accuracy"] < 0.01 and alone["distance"]["accuracy"] < 0.01
    assert abs(culled["distance"]["completeness"] - alone["distance"]["completeness"]) < 1e-3
    kept = mesh_eval.run(both, sphere_truth, samples=50_000, cull=False)
    assert not kept["culled"] and kept["mesh_samples_scored"] == 50_000
    assert abs(kept["distance"]["accuracy"] - 0.1 - alone["distance"]["accuracy"] * 0.8) < 0.005
    assert abs(kept["f_score"]["0.01"]["precision"] - 0.8) < 0.01


def test_culled_faces_keep_the_seen_outer_sheet_with_its_colours(sphere_truth, tmp_path):
    """mesh --cull on the same two spheres, the outer one green, the inner one red: every
    inner face goes, the camera-facing part of the outer one stays, with its colours and
    only the vertices its faces use."""
    outer, inner = (ply.read(sphere_mesh(tmp_path, radius)) for radius in (1.0, 0.5))
    outer.colours = np.tile(np.array([0, 255, 0], np.uint8), (len(outer.vertices), 1))
    inner.colours = np.tile(np.array([255, 0, 0], np.uint8), (len(inner.vertices), 1))
    both = merged(outer, inner)
    both.colours = np.concatenate([outer.colours, inner.colours])
    kept = visibility.seen_faces(both, sphere_truth)
    assert 0.5 * len(outer.faces) < len(kept.faces) < len(outer.faces)
    np.testing.assert_allclose(np.linalg.norm(kept.vertices, axis=1), 1.0, atol=0.01)
    np.testing.assert_array_equal(kept.colours, np.tile([0, 255, 0], (len(kept.vertices), 1)))
    assert kept.faces.min() == 0 and kept.faces.max() == len(kept.vertices) - 1
    assert len(np.unique(kept.faces)) == len(kept.vertices) and len(kept.normals) == len(kept.vertices)
    # The bottom cap goes: a camera at elevation e >= 5 degrees and distance 4 sees the unit
    # sphere where p . c > 1/4, down to z = -sin(acos(1/4) - e) >= -0.943 (-0.96 for the lattice).
    assert outer.vertices[:, 2].min() < -0.99 and kept.vertices[:, 2].min() > -0.96


def test_a_mesh_no_training_camera_sees_is_refused(sphere_truth, tmp_path, capsys):
    """The true sphere moved 100 units away: outside every camera's view."""
    far = ply.read(sphere_mesh(tmp_path, 1.0))
    path = tmp_path / "far.ply"
    ply.write(path, mesh.Mesh(far.vertices + np.float32(100.0), far.faces, far.normals))
    assert cli.main(["mesh-eval", str(path), str(sphere_truth), "--json", str(tmp_path / "m.json")]) == 2
    error = capsys.readouterr().err
    assert "no training camera" in error and "--no-cull" in error and error.count("\n") == 1, error
    assert cli.main(["mesh-eval", str(path), str(sphere_truth), "--json", str(tmp_path / "m.json"),
                     "--no-cull", "--samples", "2000"]) == 0
    assert json.loads((tmp_path / "m.json").read_text())["distance"]["accuracy"] > 90.0
