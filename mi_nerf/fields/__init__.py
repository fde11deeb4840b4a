"""Radiance fields: the interface they share, the layers and matrix products they are built of,
positional and hash-grid encodings, the MLP field and the hash-grid field.
"""
