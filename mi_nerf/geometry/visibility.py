"""What a dataset's training cameras see of a triangle mesh, the mesh itself occluding.

A point counts as seen when one training camera has it in view and the first hit of the ray
from that camera towards it is the point itself (:func:`mi_nerf.data.surface.seen_by_cameras`,
the test behind ``surface.npz``'s ``seen`` flags, cast with Mitsuba against the mesh). What
no camera sees is what a radiance field was never told about: marching cubes turns the
unconstrained density behind surfaces and under unseen undersides into interior sheets.
``mesh-eval`` scores only the seen mesh samples; ``mesh --cull`` keeps only seen faces.
"""

from __future__ import annotations

import numpy as np

from mi_nerf import backend
from mi_nerf.data import splits, surface
from mi_nerf.geometry.mesh import Mesh


def mesh_scene(mesh: Mesh):
    """A Mitsuba scene whose one shape is ``mesh`` (for ray casts against it)."""
    mi = backend.mitsuba()
    shape = mi.Mesh("mesh", len(mesh.vertices), len(mesh.faces))
    parameters = mi.traverse(shape)
    parameters["vertex_positions"] = mi.Float(np.ascontiguousarray(mesh.vertices, dtype=np.float32).reshape(-1))
    parameters["faces"] = mi.UInt32(np.ascontiguousarray(mesh.faces, dtype=np.uint32).reshape(-1))
    parameters.update()
    return mi.load_dict({"type": "scene", "mesh": shape})


def seen_points(mesh: Mesh, points: np.ndarray, dataset_path) -> np.ndarray:
    """Bool (N,): which of the (N, 3) points on ``mesh`` (scene units) one of the dataset's
    training cameras sees, the mesh occluding."""
    camera_to_world, intrinsics = splits.load_cameras(dataset_path, "train")
    return surface.seen_by_cameras(mesh_scene(mesh), points, camera_to_world, intrinsics)


def seen_faces(mesh: Mesh, dataset_path) -> Mesh:
    """``mesh`` with only the faces whose centroid a training camera sees (:func:`seen_points`),
    and only the vertices those faces use (colours and normals kept with them)."""
    centroids = mesh.vertices[mesh.faces].astype(np.float64).mean(axis=1)
    faces = mesh.faces[seen_points(mesh, centroids, dataset_path)]
    used, compact = np.unique(faces, return_inverse=True)
    return Mesh(mesh.vertices[used], compact.reshape(-1, 3).astype(np.int32), mesh.normals[used],
                None if mesh.colours is None else mesh.colours[used])
