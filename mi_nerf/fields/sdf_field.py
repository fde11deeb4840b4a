"""A surface field: a signed distance f whose zero level set is the geometry (NeuS on a hash grid).

    g   = hashgrid(u)                          u = (x_n + 1) / 2, L levels x F features
    h   = softplus_100(W_0 concat(x_n, g) + b_0)   hidden_width (softplus(100 z) / 100)
    f   = w_f h + b_f                          signed distance (box-normalised units)
    z   = W_z h + b_z                          geometry features (only at the midpoints)
    n   = grad f / |grad f|                    central differences of f (below)
    rgb = sigmoid(W_4 relu(W_3 relu(W_2 concat(z, n, gamma(d)) + b_2) + b_3) + b_4)

Everything lives in box-normalised space (the box is [-1, 1]^3): the points, the ray
directions d and the interval lengths delta the model hands :meth:`SDFField.evaluate_intervals`
are box-normalised, so f is a distance there and |grad f| = 1 is the eikonal condition.

Geometric initialisation, as instant-nsr-pl's ``VanillaMLP`` with ``sphere_init`` (after
SAL / IGR) but with a quadrature for its random rows: W_0's columns of x_n are H unit
directions u_j spread evenly over the sphere (a Fibonacci lattice, rotated at random by
the seed) where instant-nsr-pl draws N(0, 2 / H), its grid columns and b_0 are 0; w_f is
4 / H, b_f is -r. For u uniform on the sphere E[relu(u . x)] = |x| / 4, so

    f(x) = (4 / H) sum_j relu(u_j . x) - r  ~  |x_n| - r

(within 1.6% of |x| for H = 64, plus log(2) 4 / 100 = 0.028 from the softplus at x = 0): a
sphere of radius ``sphere_radius`` inside the box, |grad f| ~ 1.

Interval opacity (NeuS, Wang et al. 2021, eq. 13, as instant-nsr-pl ``models/neus.py``
``get_alpha`` computes it from the midpoint): with Phi_s(x) = sigmoid(s x), s = exp(10 v)
the learnt sharpness (``VarianceNetwork``: v starts at ``initial_sharpness`` = 0.3),

    c      = d . n                                          (cos of ray and normal)
    c'     = -(relu(0.5 - 0.5 c)(1 - r) + relu(-c) r)       (cos-annealing, r from 0 to 1)
    f_prev = f - c' delta / 2,  f_next = f + c' delta / 2  (f at the interval's edges)
    alpha  = clip((Phi_s(f_prev) - Phi_s(f_next) + 1e-5) / (Phi_s(f_prev) + 1e-5), 0, 1)

i.e. alpha_i = max((Phi_s(f(t_i)) - Phi_s(f(t_(i+1)))) / Phi_s(f(t_i)), 0), with r the
cos-annealing ratio min(1, step / cos_anneal_steps) (1 when rendering).

Gradients of f are numerical (Neuralangelo, Li et al. 2023, eq. 7-8; instant-nsr-pl's
``grad_type = 'finite_difference'``): with h = ``gradient_step`` cells of the finest hash
level (2 / finest_resolution box-normalised units a cell),

    grad_k f(x)  = (f(x + h e_k) - f(x - h e_k)) / (2 h)
    laplacian f  = sum_k (f(x + h e_k) + f(x - h e_k) - 2 f(x)) / h^2

so the training needs first-order autodiff only; both also give the eikonal and curvature
terms (mi_nerf.losses). With ``differences = 'tetrahedral'`` (Neuralangelo's other scheme)
the geometry runs at the four corners x + h v_k of a tetrahedron, v = (1, -1, -1),
(-1, -1, 1), (-1, 1, -1), (1, 1, 1), instead of seven points; as sum_k v_k = 0 and
sum_k v_k v_k^T = 4 I,

    grad f(x) ~ (1 / (4 h)) sum_k v_k f(x + h v_k) = grad f + h (f_yz, f_xz, f_xy) + O(h^2)

(first order: v_x v_y v_z = 1 at every corner, so the mixed second derivatives do not
cancel; for a surface of curvature radius R, an error of about h / R),

and f and the features at x are those of the corners' mean hidden layer (the mean of their
f is f(x) + h^2 / 2 laplacian f + O(h^4)); there is no Laplacian. Sizes:
:class:`mi_nerf.config.SDFFieldConfig`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import drjit as dr
import numpy as np

from mi_nerf import backend
from mi_nerf.config import SDFFieldConfig
from mi_nerf.fields.base_field import INTERVAL_OPACITY
from mi_nerf.fields.encoding import encoded_width, positional_encoding
from mi_nerf.fields.hash_field import HashGridParameters
from mi_nerf.fields.layers import affine, relu, sigmoid, softplus, uniform_weights

# Sharpness of the geometry MLP's softplus (instant-nsr-pl: softplus with beta = 100).
SOFTPLUS_SHARPNESS = 100.0
# s = exp(SHARPNESS_SCALE v) (NeuS's and instant-nsr-pl's VarianceNetwork).
SHARPNESS_SCALE = 10.0
# Added to numerator and denominator of the NeuS alpha (instant-nsr-pl), and to |grad f|.
ALPHA_EPSILON = 1e-5
NORMAL_EPSILON = 1e-8
# The columns of offset_points: the centre, then +e_0, -e_0, +e_1, -e_1, +e_2, -e_2.
OFFSETS = 7


class SurfaceSamples(NamedTuple):
    """What :meth:`SDFField.evaluate_intervals` hands the renderer for N intervals."""

    alpha: backend.TensorXf
    """TensorXf (N,): NeuS's interval opacity in [0, 1]."""
    rgb: backend.TensorXf
    """TensorXf (3, N): linear colour in (0, 1)."""
    gradient: backend.TensorXf
    """TensorXf (3, N): grad f at the midpoints, central differences, box-normalised."""
    laplacian: backend.TensorXf | None
    """TensorXf (N,): the Laplacian of f there, from the same differences (None: tetrahedral)."""


class _Geometry(NamedTuple):
    """The geometry MLP's outputs at N points: f (N,), grad f and unit normals (3, N), the
    Laplacian (N,) or None, the geometry features (C, N); TensorXf each."""

    sdf: object
    gradient: object
    laplacian: object
    normals: object
    features: object


def offset_points(points, step: float):
    """TensorXf (3, 7 N): the (3, N) ``points``, then the points moved by +step and -step
    along each axis in turn (x + h e_0, x - h e_0, x + h e_1, ...), N columns each."""
    parts = [points]
    for axis in range(3):
        shift = [0.0, 0.0, 0.0]
        shift[axis] = step
        offset = backend.TensorXf(shift, shape=(3, 1))
        parts += [points + offset, points - offset]
    return dr.concat(parts, axis=1)


TETRAHEDRON = ((1.0, -1.0, -1.0), (-1.0, -1.0, 1.0), (-1.0, 1.0, -1.0), (1.0, 1.0, 1.0))
"""The corners v_k of the tetrahedral differences (module docstring)."""


def tetrahedron_points(points, step: float):
    """TensorXf (3, 4 N): the (3, N) ``points`` moved by ``step`` v_k for each corner v_k of
    :data:`TETRAHEDRON` in turn, N columns each."""
    return dr.concat([points + backend.TensorXf([step * value for value in corner], shape=(3, 1))
                      for corner in TETRAHEDRON], axis=1)


def tetrahedral_gradient(values, step: float):
    """grad f TensorXf (3, N) from f at :func:`tetrahedron_points`' 4 N columns, ``values``
    TensorXf (4 N,): (1 / (4 h)) sum_k v_k f(x + h v_k), first-order accurate (module docstring)."""
    count = dr.width(values) // len(TETRAHEDRON)
    corners = [values[k * count:(k + 1) * count] for k in range(len(TETRAHEDRON))]
    rows = [sum(corner[axis] * f for corner, f in zip(TETRAHEDRON, corners)) * (0.25 / step) for axis in range(3)]
    return dr.concat([dr.reshape(backend.TensorXf, row, (1, count)) for row in rows], axis=0)


def central_differences(values, step: float):
    """(f (N,), grad f TensorXf (3, N), laplacian (N,)) from f at :func:`offset_points`'
    7 N columns, ``values`` TensorXf (7 N,) (module docstring's formulas; units of f per unit
    of the points)."""
    count = dr.width(values) // OFFSETS
    centre = values[:count]
    plus = [values[(1 + 2 * axis) * count:(2 + 2 * axis) * count] for axis in range(3)]
    minus = [values[(2 + 2 * axis) * count:(3 + 2 * axis) * count] for axis in range(3)]
    gradient = dr.concat([dr.reshape(backend.TensorXf, (p - m) * (0.5 / step), (1, count))
                          for p, m in zip(plus, minus)], axis=0)
    laplacian = sum(p + m for p, m in zip(plus, minus)) - 6.0 * centre
    return centre, gradient, laplacian * (1.0 / step**2)


def numerical_gradient(function, points, step: float):
    """:func:`central_differences` of ``function`` ((3, M) points -> TensorXf (M,)) at (3, N)
    ``points`` with step ``step``: (f (N,), grad f (3, N), laplacian (N,))."""
    return central_differences(function(offset_points(points, step)), step)


def cos_annealed(cosine, ratio):
    """NeuS's annealed cos c' = -(relu(0.5 - 0.5 c)(1 - r) + relu(-c) r) <= 0 of the cos c
    between ray and normal (TensorXf (N,)), r = ``ratio`` in [0, 1] (a float or TensorXf (1,)). At r = 1 it is
    min(c, 0): an interval the ray leaves the surface through is transparent; before, every
    interval gets some opacity, which helps the start of training."""
    return -(relu(0.5 - 0.5 * cosine) * (1.0 - ratio) + relu(-cosine) * ratio)


def logistic_alphas(sdf, cosine, lengths, sharpness, ratio=1.0):
    """NeuS's unbiased interval opacity (module docstring).

    Args:
        sdf: TensorXf (N,), f at the intervals' midpoints (box-normalised units).
        cosine: TensorXf (N,), d . n at the midpoints.
        lengths: TensorXf (N,), delta of each interval (box-normalised units).
        sharpness: s > 0 (1 / box-normalised unit): a float or a TensorXf (1,).
        ratio: the cos-annealing ratio r in [0, 1], a float or TensorXf (1,).

    Returns:
        TensorXf (N,) in [0, 1], 0 for an interval of length 0. Example: f = 0 at the midpoint of an interval of length 0.1
        crossed head-on (c = -1), s = 20: Phi(1) = 0.731059, Phi(-1) = 0.268941,
        alpha = (0.462117 + 1e-5) / (0.731059 + 1e-5) = 0.632126.
    """
    half_step = cos_annealed(cosine, ratio) * lengths * 0.5
    previous = sigmoid((sdf - half_step) * sharpness)
    following = sigmoid((sdf + half_step) * sharpness)
    alpha = dr.clip((previous - following + ALPHA_EPSILON) / (previous + ALPHA_EPSILON), 0.0, 1.0)
    # The epsilon gives every interval an opacity of at least about 1e-5; one of length 0 (a ray
    # that misses the box) has none.
    return dr.select(lengths > 0, alpha, 0.0)


def cell_opacity(sdf, cell_diagonal: float, length: float, sharpness):
    """The most opaque a head-on interval of ``length`` could be somewhere in a grid cell of
    diagonal ``cell_diagonal`` whose f was measured as ``sdf`` (TensorXf (N,)) at one point of
    it (box-normalised units). If the surface crosses the cell, it passes within a diagonal of
    that point, so with |grad f| ~ 1 f is moved towards 0 by the diagonal,
    f' = sign(f) max(|f| - diagonal, 0), and the result is :func:`logistic_alphas` of f' with
    c = -1. A cell the surface may cross gets the alpha of an interval centred on the surface,
    (Phi(s l / 2) - Phi(-s l / 2)) / Phi(s l / 2), whatever the sharpness s; one well outside,
    about 0 (the occupancy grid, mi_nerf.rendering.occupancy)."""
    nearest = dr.sign(sdf) * relu(dr.abs(sdf) - cell_diagonal)
    return logistic_alphas(nearest, dr.full(backend.TensorXf, -1.0, sdf.shape), dr.full(backend.TensorXf, length,
                                                                                        sdf.shape), sharpness)


def logistic_density(sdf, sharpness):
    """NeuS's S-density phi_s(f) = s e^(-s f) / (1 + e^(-s f))^2 = s Phi_s(f) (1 - Phi_s(f))
    (1 / box-normalised unit), peaking at s / 4 on the surface: the field's stand-in for a
    density (meshes at a density threshold, mi_nerf.geometry). sdf TensorXf (N,)."""
    inside = sigmoid(sdf * sharpness)
    return sharpness * inside * (1.0 - inside)


def sphere_directions(count: int, generator: np.random.Generator) -> np.ndarray:
    """(count, 3) float32 unit vectors evenly over the sphere: the Fibonacci lattice
    z_k = 1 - (2 k + 1) / count, longitude pi (1 + sqrt 5) (k + 1/2), turned by a random
    rotation from ``generator``."""
    k = np.arange(count) + 0.5
    height = 1.0 - 2.0 * k / count
    longitude = math.pi * (1.0 + math.sqrt(5.0)) * k
    ring = np.sqrt(1.0 - height**2)
    lattice = np.stack([ring * np.cos(longitude), ring * np.sin(longitude), height], axis=1)
    rotation, _ = np.linalg.qr(generator.normal(size=(3, 3)))
    return (lattice @ rotation.T).astype(np.float32)


class SDFField(HashGridParameters):
    """Signed-distance surface field; see the module docstring. It hands interval opacities
    (``hands = INTERVAL_OPACITY``): the model calls :meth:`evaluate_intervals`."""

    hands = INTERVAL_OPACITY

    def __init__(self, config: SDFFieldConfig = SDFFieldConfig(), seed: int = 0):
        super().__init__(config, seed)

    def parameter_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape: the hash table (flat), the MLP weights (out, in) and biases, and
        the sharpness variable v (1,)."""
        config = self.config
        directions = encoded_width(config.direction_frequencies) if config.view_dependent else 0
        layers = {
            "geometry.0": (config.hidden_width, 3 + config.grid_features),
            "geometry.sdf": (1, config.hidden_width),
            "geometry.features": (config.geometry_features, config.hidden_width),
            "colour.0": (config.colour_width, config.geometry_features + 3 + directions),
            "colour.1": (config.colour_width, config.colour_width),
            "colour.2": (3, config.colour_width),
        }
        return self._shapes_with(layers, sharpness=(1,))

    def _initial_parameters(self, seed: int) -> dict[str, np.ndarray]:
        """The geometric initialisation of the module docstring; the colour MLP as the hash field's."""
        generator = np.random.default_rng(seed)
        config = self.config
        shapes = self.parameter_shapes()
        parameters = {name: np.zeros(shape, np.float32) for name, shape in shapes.items()}
        parameters["hash.table"] = self.grid.initial_table(seed)
        parameters["sharpness"][:] = config.initial_sharpness
        hidden = config.hidden_width
        parameters["geometry.0.weight"][:, :3] = sphere_directions(hidden, generator)
        parameters["geometry.sdf.weight"][:] = 4.0 / hidden
        parameters["geometry.sdf.bias"][:] = -config.sphere_radius
        parameters["geometry.features.weight"] = uniform_weights(shapes["geometry.features.weight"], 1.0, generator)
        for name in ("colour.0", "colour.1", "colour.2"):
            gain = 1.0 if name == "colour.2" else 2.0
            parameters[f"{name}.weight"] = uniform_weights(shapes[f"{name}.weight"], gain, generator)
        return parameters

    @property
    def sharpness(self):
        """s = exp(10 v), TensorXf (1,) (1 / box-normalised unit), differentiable in v."""
        return dr.exp(SHARPNESS_SCALE * self._parameters["sharpness"])

    @property
    def gradient_step(self) -> float:
        """h of the finite differences: ``gradient_step`` cells of the finest level, box-normalised."""
        return self.gradient_step_at(None)

    def active_levels(self, step: int | None) -> int:
        """Hash levels active at training ``step`` (coarse-to-fine, ``initial_levels`` +
        step // ``level_every``, at most all); all of them when ``step`` is None or the
        schedule is off."""
        config = self.config
        if step is None or config.initial_levels == 0:
            return config.levels
        return min(config.levels, config.initial_levels + step // config.level_every)

    def gradient_step_at(self, step: int | None) -> float:
        """h at training ``step``: ``gradient_step`` cells of the finest active level l, whose
        resolution is base b^(l - 1) (the finest level's: finest_resolution), box-normalised."""
        config = self.config
        resolution = config.base_resolution * config.per_level_scale ** (self.active_levels(step) - 1)
        return config.gradient_step * 2.0 / resolution

    def hidden(self, points, step: int | None = None):
        """TensorXf (hidden_width, N): the geometry MLP's hidden layer h at (3, N) box-normalised
        points, the hash levels inactive at training ``step`` masked to 0."""
        features = self._grid_features(points)
        active = self.active_levels(step)
        if active < self.config.levels:
            width = self.config.features_per_level
            mask = [1.0] * (active * width) + [0.0] * ((self.config.levels - active) * width)
            features = features * backend.TensorXf(np.asarray(mask, np.float32).reshape(-1, 1))  # data, not a literal
        pre_activation = affine(self._parameters, "geometry.0", points, features)
        return softplus(SOFTPLUS_SHARPNESS * pre_activation) * (1.0 / SOFTPLUS_SHARPNESS)

    def sdf_at(self, points):
        """f TensorXf (N,) at (3, N) box-normalised points (box-normalised units)."""
        return affine(self._parameters, "geometry.sdf", self.hidden(points))[0]

    def density_at(self, points):
        """:func:`logistic_density` of f at (3, N) box-normalised points (no colour)."""
        return logistic_density(self.sdf_at(points), self.sharpness)

    def colour_from(self, features, normals, directions):
        """rgb (3, N) from (geometry_features, N) features, (3, N) unit normals and (3, N)
        unit view directions."""
        encoded = positional_encoding(directions, self.config.direction_frequencies) if self.config.view_dependent else None
        hidden = relu(affine(self._parameters, "colour.0", dr.concat([features, normals], axis=0), encoded))
        hidden = relu(affine(self._parameters, "colour.1", hidden))
        return sigmoid(affine(self._parameters, "colour.2", hidden))

    def gradient_at(self, points):
        """grad f TensorXf (3, N) at (3, N) box-normalised points, by the field's differences
        (module docstring)."""
        return self._geometry(points).gradient

    def evaluate(self, points, directions):
        """(:func:`logistic_density` of f, rgb TensorXf (3, N)) at (3, N) box-normalised points seen
        along (3, N) unit directions, the colour head given the normal there: the density-field
        view of this field (mesh vertex colours)."""
        geometry = self._geometry(points)
        return logistic_density(geometry.sdf, self.sharpness), self.colour_from(geometry.features, geometry.normals,
                                                                                 directions)

    def _geometry(self, points, step: int | None = None) -> "_Geometry":
        """The geometry MLP up to f at the finite-difference points of the N centres (3, N)
        ``points`` (box-normalised): their six axis neighbours and themselves (central,
        :func:`offset_points`), or the four tetrahedron corners (:func:`tetrahedron_points`,
        f and the features from their mean hidden layer); the features z only for the centres.
        ``laplacian`` is None for the tetrahedral scheme. ``step``: the training step (the
        active levels and h, :meth:`gradient_step_at`), None when rendering."""
        count = points.shape[1]
        step_size = self.gradient_step_at(step)
        if self.config.differences == "tetrahedral":
            hidden = self.hidden(tetrahedron_points(points, step_size), step)
            gradient = tetrahedral_gradient(affine(self._parameters, "geometry.sdf", hidden)[0], step_size)
            centre = sum(hidden[:, k * count:(k + 1) * count] for k in range(len(TETRAHEDRON))) * (1.0 / len(TETRAHEDRON))
            sdf, laplacian = affine(self._parameters, "geometry.sdf", centre)[0], None
        else:
            hidden = self.hidden(offset_points(points, step_size), step)
            sdf, gradient, laplacian = central_differences(affine(self._parameters, "geometry.sdf", hidden)[0],
                                                           step_size)
            centre = hidden[:, :count]
        norm = dr.sqrt(dr.sum(dr.square(gradient), axis=0)) + NORMAL_EPSILON
        normals = gradient / dr.reshape(backend.TensorXf, norm, (1, count))
        features = affine(self._parameters, "geometry.features", centre)
        return _Geometry(sdf, gradient, laplacian, normals, features)

    def evaluate_intervals(self, points, directions, lengths, step: int | None = None) -> SurfaceSamples:
        """The renderer's inputs for N intervals: their midpoints ``points`` (3, N), the rays'
        unit ``directions`` (3, N) and the intervals' ``lengths`` (N,), all box-normalised, at
        training ``step`` (the cos-annealing ratio, :meth:`anneal_ratio`, and the active levels;
        None when rendering). The geometry as :meth:`_geometry`."""
        geometry = self._geometry(points, step)
        cosine = dr.sum(geometry.normals * directions, axis=0)
        # Opaque: as a literal, each step's new ratio would compile every kernel of the step anew.
        ratio = dr.opaque(backend.TensorXf, self.anneal_ratio(step), (1,))
        alpha = logistic_alphas(geometry.sdf, cosine, lengths, self.sharpness, ratio)
        rgb = self.colour_from(geometry.features, geometry.normals, directions)
        return SurfaceSamples(alpha, rgb, geometry.gradient, geometry.laplacian)

    def anneal_ratio(self, step: int | None) -> float:
        """The cos-annealing ratio at training ``step``: min(1, step / cos_anneal_steps); 1
        when ``step`` is None (rendering) or cos_anneal_steps is 0."""
        if step is None or self.config.cos_anneal_steps == 0:
            return 1.0
        return min(1.0, step / self.config.cos_anneal_steps)
