"""Datasets: the Blender-style format on disk, cameras, rays, ground-truth surface samples, and
dataset generation with Mitsuba from the built-in scenes (`scenes`) or a user's XML scene.
"""
