"""Analytic radiance fields and ray bundles that stand in for trained models in tests."""

import drjit as dr
import numpy as np

from mi_nerf import config
from mi_nerf.backend import Array3f, Float
from mi_nerf.data.rays import RayBatch
from mi_nerf.data.splits import SceneBounds
from mi_nerf.model import NeRFModel


class SolidSphere:
    """Density ``density`` / scene unit inside a sphere of radius 0.5 (box units), 0 outside,
    and optionally ``fog`` inside radius 0.9 (a translucent shell around the solid core);
    colour varies with position. Stands in for a trained opaque object."""

    def __init__(self, density: float = 60.0, fog: float = 0.0):
        self.density, self.fog = density, fog

    def evaluate(self, points, directions):
        sigma, features = self.density_and_features(points)
        return sigma, self.colour_from(features, directions)

    def density_and_features(self, points):
        return self.density_at(points), points

    def colour_from(self, features, directions):
        return 0.5 + 0.4 * features

    def density_at(self, points):
        radius = points[0] * points[0] + points[1] * points[1] + points[2] * points[2]
        return dr.select(radius < 0.25, self.density, dr.select(radius < 0.81, self.fog, 0.0))


def sphere_model(*overrides: str, field=None) -> NeRFModel:
    """A ``tiny``-preset single-field model over the box [-1, 1]^3 (near 0.5, far 8) whose
    coarse field is ``field`` (default :class:`SolidSphere`), 96 samples per ray."""
    settings = config.resolve("tiny", None, ["sampling.samples_coarse=96", "sampling.segment_samples=8", *overrides])
    model = NeRFModel(settings, SceneBounds(np.array([[-1.0] * 3, [1.0] * 3]), 0.5, 8.0))
    model.coarse = SolidSphere() if field is None else field
    return model


def rays_at_sphere(count: int = 400, spread: float = 0.6, seed: int = 0) -> RayBatch:
    """Rays from a camera at z = -3 towards points uniform in [-spread, spread]^2 at z = 0: with
    the default spread some miss the sphere and most hit it; beyond 1 some miss the box."""
    generator = np.random.default_rng(seed)
    targets = np.column_stack([generator.uniform(-spread, spread, (count, 2)), np.zeros(count)])
    origins = np.tile([0.0, 0.0, -3.0], (count, 1))
    directions = targets - origins
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)

    def vectors(values):
        return Array3f(*(Float(column.astype(np.float32)) for column in values.T))

    ones = Float(np.ones(count, np.float32))
    return RayBatch(vectors(origins), vectors(directions), Float(directions[:, 2].astype(np.float32)),
                    vectors(origins), ones)
