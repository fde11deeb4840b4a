"""Geometry out of a trained field: meshes (marching cubes), PLY files, visibility from the
training cameras, camera paths and videos, and the field as NumPy functions.
"""
