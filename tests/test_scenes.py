"""The built-in procedural scenes and the example XML scenes load, fit their boxes and render."""

from __future__ import annotations

import pathlib
import time

import numpy as np
import pytest

from mi_nerf import backend
from mi_nerf.data import scenes

mi = backend.mitsuba()

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "scenes"
EXPECTED_ORDER = ["sphere", "blocks", "plant", "glossy", "glass", "wires", "checker"]
SENSOR_AND_INTEGRATOR_TYPES = {
    "perspective", "thinlens", "orthographic", "path", "direct", "aov", "depth", "volpath", "prb",
}
MAX_TRIANGLES = 100_000
LIMIT = 1.5


def load(scene: scenes.BuiltinScene):
    """The scene built and loaded by Mitsuba."""
    return mi.load_dict(scene.build())


def tiny_render(loaded_scene, scene: scenes.BuiltinScene) -> np.ndarray:
    """A 16x16 RGBA render at 4 spp from distance 4 above the box centre, emitters hidden."""
    low, high = (np.array(corner) for corner in scene.bounding_box)
    target = (low + high) / 2.0
    origin = target + 4.0 * np.array([0.6, -0.5, 0.62]) / np.linalg.norm([0.6, -0.5, 0.62])
    to_world = mi.ScalarTransform4f().look_at(
        origin=[float(value) for value in origin], target=[float(value) for value in target], up=[0.0, 0.0, 1.0]
    )
    sensor = mi.load_dict({
        "type": "perspective",
        "fov": 40.0,
        "to_world": to_world,
        "film": {"type": "hdrfilm", "width": 16, "height": 16, "pixel_format": "rgba"},
        "sampler": {"type": "independent", "sample_count": 4},
    })
    integrator = mi.load_dict({"type": "path", "max_depth": scene.max_depth, "hide_emitters": True})
    return np.array(mi.render(loaded_scene, sensor=sensor, integrator=integrator, seed=0))


def triangle_count(loaded_scene) -> int:
    """Triangles in all mesh shapes of a loaded scene (analytic shapes count zero)."""
    return sum(shape.face_count() for shape in loaded_scene.shapes() if isinstance(shape, mi.Mesh))


def test_registry_order_default_and_names():
    assert list(scenes.SCENES) == EXPECTED_ORDER
    assert scenes.DEFAULT_SCENE == "blocks"
    for name, scene in scenes.SCENES.items():
        assert scene.name == name
        assert scenes.get(name) is scene


def test_unknown_scene_names_the_valid_ones():
    with pytest.raises(ValueError) as error:
        scenes.get("nope")
    assert isinstance(error.value, KeyError)
    message = str(error.value)
    assert "nope" in message
    for name in EXPECTED_ORDER:
        assert name in message


@pytest.mark.parametrize("name", EXPECTED_ORDER)
def test_declared_metadata(name):
    scene = scenes.get(name)
    low, high = (np.array(corner) for corner in scene.bounding_box)
    assert np.all(low < high)
    assert np.all(low >= -LIMIT) and np.all(high <= LIMIT)
    assert 1 <= scene.max_depth <= 12
    assert len(scene.description) > 20


@pytest.mark.parametrize("name", EXPECTED_ORDER)
def test_scene_builds_fits_and_renders(name):
    scene = scenes.get(name)
    scene_dict = scene.build()
    assert scene_dict["type"] == "scene"
    assert "sensor" not in scene_dict and "integrator" not in scene_dict
    for value in scene_dict.values():
        if isinstance(value, dict):
            assert value.get("type") not in SENSOR_AND_INTEGRATOR_TYPES

    loaded = mi.load_dict(scene_dict)
    assert len(loaded.emitters()) >= 1
    assert triangle_count(loaded) < MAX_TRIANGLES
    actual = loaded.bbox()
    low, high = (np.array(corner) for corner in scene.bounding_box)
    assert np.all(np.array(actual.min) >= low - 1e-6), (actual, scene.bounding_box)
    assert np.all(np.array(actual.max) <= high + 1e-6), (actual, scene.bounding_box)

    image = tiny_render(loaded, scene)
    assert image.shape == (16, 16, 4)
    assert np.all(np.isfinite(image))
    alpha = image[..., 3]
    assert np.any(alpha > 0) and np.any(alpha == 0)


@pytest.mark.parametrize("name", EXPECTED_ORDER)
def test_scene_is_deterministic_and_quick_to_build(name):
    scene = scenes.get(name)
    first = load(scene).bbox()
    start = time.perf_counter()
    second = load(scene).bbox()
    assert time.perf_counter() - start < 1.0
    assert np.array_equal(np.array(first.min), np.array(second.min))
    assert np.array_equal(np.array(first.max), np.array(second.max))


def test_sphere_is_the_unit_sphere_at_the_origin():
    loaded = load(scenes.get("sphere"))
    (shape,) = loaded.shapes()
    assert shape.class_name() == "Sphere"
    matrix = np.array(mi.traverse(shape)["to_world"].matrix).reshape(4, 4)
    np.testing.assert_allclose(matrix, np.eye(4), atol=1e-7)
    box = loaded.bbox()
    np.testing.assert_allclose(np.array(box.min), [-1.0, -1.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(np.array(box.max), [1.0, 1.0, 1.0], atol=1e-6)
    hit = loaded.ray_intersect(mi.Ray3f(mi.Point3f(0.3, 0.2, 4.0), mi.Vector3f(0.0, 0.0, -1.0)))
    np.testing.assert_allclose(np.array(hit.t), [4.0 - np.sqrt(1.0 - 0.3**2 - 0.2**2)], atol=1e-5)


def test_example_scene_loads_with_emitter_and_sensor():
    loaded = mi.load_file(str(EXAMPLES / "example_scene.xml"))
    assert len(loaded.emitters()) == 1
    assert len(loaded.sensors()) == 1
    assert len(loaded.shapes()) == 3


def test_example_scene_without_emitter_loads():
    loaded = mi.load_file(str(EXAMPLES / "example_scene_no_emitter.xml"))
    assert len(loaded.emitters()) == 0
    assert len(loaded.shapes()) == 3
