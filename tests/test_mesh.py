"""Mesh extraction from density callables, vertex colours, the automatic threshold, PLY files."""

import math
import time

import numpy as np
import plyfile
import pytest

from mi_nerf.errors import UserError
from mi_nerf.geometry import mesh, ply

BOX = np.array([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]])
RESOLUTION = 48
SPACING = 3.0 / (RESOLUTION - 1)


def sphere_density(points):
    """20 (1.5 - |p|) inside radius 1.5, 0 outside: density 10 on the unit sphere."""
    return 20.0 * np.maximum(0.0, 1.5 - np.linalg.norm(points, axis=1))


def test_marching_cubes_on_a_sphere_density_gives_the_unit_sphere_with_outward_normals():
    result = mesh.extract_mesh(sphere_density, BOX, threshold=10.0, resolution=RESOLUTION)
    vertices, faces, normals = result.mesh.vertices, result.mesh.faces, result.mesh.normals
    assert vertices.dtype == np.float32 and faces.dtype == np.int32 and len(faces) > 1000
    radius = np.linalg.norm(vertices, axis=1)
    assert np.abs(radius - 1.0).max() < SPACING
    outward = vertices / radius[:, None]
    assert np.min(np.sum(normals * outward, axis=1)) > 0.95
    corners = vertices[faces]
    winding = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    assert np.all(np.sum(winding * corners.mean(axis=1), axis=1) > 0), "counter-clockwise seen from outside"
    assert result.evaluated_points == RESOLUTION**3


def shell_density(points):
    """10 in the shell 0.5 < |p| < 1 (a hollow ball), 0 in its cavity and outside."""
    radius = np.linalg.norm(points, axis=1)
    return np.where((radius > 0.5) & (radius < 1.0), 10.0, 0.0)


def test_an_enclosed_cavity_is_filled_so_only_the_outer_surface_is_meshed():
    vertices = mesh.extract_mesh(shell_density, BOX, threshold=5.0, resolution=RESOLUTION).mesh.vertices
    radius = np.linalg.norm(vertices, axis=1)
    assert np.abs(radius - 1.0).max() < SPACING, "no vertex on the cavity's wall at radius 0.5"
    points = mesh.lattice_points(BOX, RESOLUTION, 0, RESOLUTION**3)
    lattice = shell_density(points).reshape((RESOLUTION,) * 3)
    filled = mesh.fill_cavities(lattice, 5.0)
    radius = np.linalg.norm(points, axis=1).reshape((RESOLUTION,) * 3)
    assert np.all(filled[radius < 1.0] == 10.0), "the shell kept, its cavity raised to the largest density"
    assert np.all(filled[radius >= 1.0] == 0.0), "nothing outside the shell changes"
    centre = RESOLUTION // 2
    assert filled[centre, centre, centre] == 10.0 and filled[0, 0, 0] == 0.0


def test_a_cavity_open_to_the_box_boundary_is_not_filled():
    def open_shell(points):  # the shell cut open by the half-space x > 0.2, through the cavity to the box's face
        return np.where(points[:, 0] > 0.2, 0.0, shell_density(points))

    lattice = open_shell(mesh.lattice_points(BOX, RESOLUTION, 0, RESOLUTION**3)).reshape((RESOLUTION,) * 3)
    assert np.array_equal(mesh.fill_cavities(lattice, 5.0), lattice)
    radius = np.linalg.norm(mesh.extract_mesh(open_shell, BOX, threshold=5.0, resolution=RESOLUTION).mesh.vertices,
                            axis=1)
    assert radius.min() < 0.5 + SPACING, "the inner wall is visible through the opening and meshed"


def test_the_lattice_includes_the_box_corners():
    points = mesh.lattice_points(BOX, 4, 0, 64)
    np.testing.assert_array_equal(points[0], BOX[0])
    np.testing.assert_array_equal(points[-1], BOX[1])
    np.testing.assert_allclose(points[1], [-1.5, -1.5, -0.5])  # k moves fastest, spacing 3 / 3
    np.testing.assert_allclose(points[4 * 4], [-0.5, -1.5, -1.5])


def test_chunking_gives_exactly_the_result_of_one_chunk():
    whole = mesh.extract_mesh(sphere_density, BOX, 10.0, RESOLUTION, chunk=RESOLUTION**3).mesh
    pieces = mesh.extract_mesh(sphere_density, BOX, 10.0, RESOLUTION, chunk=1000).mesh
    for name in ("vertices", "faces", "normals"):
        np.testing.assert_array_equal(getattr(whole, name), getattr(pieces, name))


def test_empty_cells_are_never_evaluated_and_skipping_them_changes_nothing():
    asked = []

    def recording_density(points):
        asked.append(points.copy())
        return sphere_density(points)

    def occupied(points):  # the density is 0 beyond radius 1.5, so this only skips empty space
        return np.linalg.norm(points, axis=1) < 1.6

    skipped = mesh.extract_mesh(recording_density, BOX, 10.0, RESOLUTION, occupied_function=occupied, chunk=5000)
    asked = np.concatenate(asked)
    assert np.all(np.linalg.norm(asked, axis=1) < 1.6)
    lattice = mesh.lattice_points(BOX, RESOLUTION, 0, RESOLUTION**3)
    inside = int(np.count_nonzero(np.linalg.norm(lattice, axis=1) < 1.6))
    assert skipped.evaluated_points == len(asked) == inside < 0.6 * RESOLUTION**3
    full = mesh.extract_mesh(sphere_density, BOX, 10.0, RESOLUTION).mesh
    for name in ("vertices", "faces", "normals"):
        np.testing.assert_array_equal(getattr(skipped.mesh, name), getattr(full, name))


def test_a_field_without_a_surface_at_the_threshold_is_an_error():
    with pytest.raises(UserError, match=r"no surface at threshold 50: the density over the box lies in \[0, 30\]"):
        mesh.extract_mesh(sphere_density, BOX, threshold=50.0, resolution=9)  # holds the centre
    with pytest.raises(UserError, match="no surface at threshold"):
        mesh.extract_mesh(lambda points: np.ones(len(points)), BOX, threshold=1.0, resolution=8)

    def broken_at_one_corner(points):
        return np.where(np.all(points == 1.5, axis=1), np.nan, sphere_density(points))

    with pytest.raises(UserError, match="not finite at 1 lattice points"):
        mesh.extract_mesh(broken_at_one_corner, BOX, 10.0, resolution=8)


def test_vertex_colours_look_along_the_inward_normal_and_are_encoded_to_srgb():
    vertices = np.zeros((4, 3), np.float32)
    normals = np.eye(4, 3, dtype=np.float32)[[0, 1, 2, 0]]
    seen = []

    def colour(points, view_directions):
        seen.append(view_directions.copy())
        return np.array([[0.0, 0.001, 0.25], [1.0, 0.0, 0.0], [0.25, 0.25, 0.25], [2.0, -1.0, 0.001]])

    colours = mesh.vertex_colours(colour, vertices, normals)
    np.testing.assert_array_equal(seen[0], -normals)
    # sRGB(0.001) = 12.92 * 0.001 -> 3.3; sRGB(0.25) = 1.055 * 0.25^(1/2.4) - 0.055 = 0.5371 -> 137
    np.testing.assert_array_equal(colours, [[0, 3, 137], [255, 0, 0], [137, 137, 137], [255, 0, 3]])
    assert colours.dtype == np.uint8


def test_half_transmittance_distance_worked_examples():
    edges = np.array([[0.0, 1.0, 2.0, 3.0], [0.0, 1.0, 2.0, 3.0], [0.0, 2.0, 4.0, 6.0]])
    sigmas = np.array([[0.0, 1.0, 1.0], [0.0, 0.1, 0.1], [1.0, 0.0, 0.0]])
    t = mesh.half_transmittance_distance(edges, sigmas)
    np.testing.assert_allclose(t[0], 1.0 + math.log(2.0))
    assert math.isnan(t[1])  # optical depth 0.2 < ln 2: never half
    np.testing.assert_allclose(t[2], math.log(2.0))


def ramp_density(points, slope=50.0):
    """slope (1 - |p|) inside the unit sphere: along a ray through the centre the optical depth
    at depth s below the surface is slope s^2 / 2."""
    return slope * np.maximum(0.0, 1.0 - np.linalg.norm(points, axis=1))


def test_auto_threshold_is_the_density_at_half_transmittance_on_an_analytic_field():
    """T = 1/2 at depth s* = sqrt(2 ln 2 / 50) = 0.16651, where the density is 50 s* = 8.3255."""
    directions = np.random.default_rng(0).normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    origins = -3.0 * directions  # rays through the centre
    points = mesh.half_transmittance_points(ramp_density, origins, directions, np.full(200, 1.5),
                                            np.full(200, 3.0), samples=512)
    depth = math.sqrt(2.0 * math.log(2.0) / 50.0)
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), 1.0 - depth, atol=2e-3)
    threshold = mesh.auto_threshold(ramp_density, points)
    assert abs(threshold - 50.0 * depth) < 0.01 * 50.0 * depth
    vertices = mesh.extract_mesh(ramp_density, BOX, threshold, RESOLUTION).mesh.vertices
    assert np.abs(np.linalg.norm(vertices, axis=1) - (1.0 - depth)).max() < SPACING
    with pytest.raises(UserError, match="field is empty"):
        mesh.auto_threshold(ramp_density, np.zeros((0, 3)))


# --- PLY ---------------------------------------------------------------------------------------


def small_mesh(colours=True):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.5]], np.float32)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    normals = (vertices - 0.25) / np.linalg.norm(vertices - 0.25, axis=1, keepdims=True)
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]], np.uint8) if colours else None
    return mesh.Mesh(vertices, faces, normals.astype(np.float32), rgb)


def test_written_ply_reads_back_with_plyfile(tmp_path):
    original = small_mesh()
    path = tmp_path / "tetra.ply"
    ply.write(path, original)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    data = plyfile.PlyData.read(str(path))
    vertex, face = data["vertex"], data["face"]
    assert data.byte_order == "<" and not data.text
    assert [(p.name, p.val_dtype) for p in vertex.properties] == [
        ("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"),
        ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    assert (face.properties[0].len_dtype, face.properties[0].val_dtype) == ("u1", "i4")
    np.testing.assert_array_equal(np.stack([vertex[a] for a in "xyz"], axis=1), original.vertices)
    np.testing.assert_array_equal(np.stack([vertex[a] for a in ("nx", "ny", "nz")], axis=1), original.normals)
    np.testing.assert_array_equal(np.stack([vertex[c] for c in ("red", "green", "blue")], axis=1), original.colours)
    np.testing.assert_array_equal(np.stack(face["vertex_indices"]), original.faces)
    back = ply.read(path)
    for name in ("vertices", "faces", "normals", "colours"):
        np.testing.assert_array_equal(getattr(back, name), getattr(original, name))


@pytest.mark.parametrize("text, byte_order", [(True, "="), (False, ">"), (False, "<")])
def test_ply_files_written_by_plyfile_are_read(tmp_path, text, byte_order):
    original = small_mesh(colours=False)
    vertex = np.array([tuple(v) + (0.5,) for v in original.vertices.astype(np.float64)],
                      dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("quality", "f4")])
    face = np.array([(list(f),) for f in original.faces], dtype=[("vertex_index", "O")])
    edge = np.array([(0, 1)], dtype=[("vertex1", "i4"), ("vertex2", "i4")])
    elements = [plyfile.PlyElement.describe(vertex, "vertex"),
                plyfile.PlyElement.describe(face, "face", len_types={"vertex_index": "u1"},
                                            val_types={"vertex_index": "u4"}),
                plyfile.PlyElement.describe(edge, "edge")]
    path = tmp_path / "other.ply"
    plyfile.PlyData(elements, text=text, byte_order=byte_order).write(str(path))
    back = ply.read(path)
    np.testing.assert_array_equal(back.vertices, original.vertices)
    np.testing.assert_array_equal(back.faces, original.faces)
    assert back.colours is None and not back.normals.any()


def test_damaged_ply_files_are_refused_with_the_file_named(tmp_path):
    path = tmp_path / "mesh.ply"
    with pytest.raises(UserError, match="mesh file not found"):
        ply.read(path)
    path.write_text("solid stl\n")
    with pytest.raises(UserError, match="not a PLY file"):
        ply.read(path)
    ply.write(path, small_mesh())
    whole = path.read_bytes()
    path.write_bytes(whole[:-5])
    with pytest.raises(UserError, match=f"{path}: the face data is cut short"):
        ply.read(path)
    quads = plyfile.PlyElement.describe(np.array([([0, 1, 2, 3],)], dtype=[("vertex_indices", "O")]), "face")
    vertices = plyfile.PlyElement.describe(np.zeros(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")]), "vertex")
    plyfile.PlyData([vertices, quads]).write(str(path))
    with pytest.raises(UserError, match="only triangle meshes"):
        ply.read(path)
    outside = plyfile.PlyElement.describe(np.array([([0, 1, 7],)], dtype=[("vertex_indices", "O")]), "face")
    plyfile.PlyData([vertices, outside]).write(str(path))
    with pytest.raises(UserError, match=r"face indices outside 0 \.\. 3"):
        ply.read(path)


@pytest.mark.benchmark
def test_benchmark_extracting_an_analytic_field_at_256():
    """256^3 lattice of an analytic density (-m benchmark -s): evaluation and marching cubes."""
    for _ in range(2):
        start = time.perf_counter()
        result = mesh.extract_mesh(sphere_density, BOX, 10.0, resolution=256)
        total = time.perf_counter() - start
    print(f"\n256^3 sphere: {total:.2f} s ({result.lattice_seconds:.2f} s lattice, {result.marching_seconds:.2f} s "
          f"marching cubes), {len(result.mesh.faces)} faces")
