"""PLY triangle meshes: a binary little-endian writer and a reader for the common layouts.

Written files hold::

    element vertex V: float x, y, z; float nx, ny, nz; uchar red, green, blue (when coloured)
    element face F:   list uchar int vertex_indices (always 3)

The reader takes ``binary_little_endian``, ``binary_big_endian`` and ``ascii`` files with any
scalar vertex properties (x, y, z required; nx, ny, nz and red, green, blue read when
present) and a face element whose only property is a list of vertex indices, all triangles.
Other elements are allowed after the faces and ignored. Every problem is a UserError naming
the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mi_nerf.data import files
from mi_nerf.errors import UserError
from mi_nerf.geometry.mesh import Mesh

SCALAR_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
BYTE_ORDERS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "<"}
FACE_LISTS = ("vertex_indices", "vertex_index")


def write(path: str | Path, mesh: Mesh) -> None:
    """Write ``mesh`` as a binary little-endian PLY, atomically."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if mesh.colours is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(mesh.vertices), dtype=fields)
    for axis, name in enumerate("xyz"):
        vertices[name] = mesh.vertices[:, axis]
        vertices["n" + name] = mesh.normals[:, axis]
    if mesh.colours is not None:
        for channel, name in enumerate(("red", "green", "blue")):
            vertices[name] = mesh.colours[:, channel]
    faces = np.empty(len(mesh.faces), dtype=[("count", "u1"), ("indices", "<i4", (3,))])
    faces["count"] = 3
    faces["indices"] = mesh.faces
    inverse_types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by mi_nerf",
              f"element vertex {len(vertices)}", *(f"property {inverse_types[kind]} {name}" for name, kind in fields),
              f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    with files.atomic_path(path) as temporary:
        with open(temporary, "wb") as handle:
            handle.write(("\n".join(header) + "\n").encode("ascii"))
            handle.write(vertices.tobytes())
            handle.write(faces.tobytes())


def _parse_header(path: Path, raw: bytes):
    """(format, [(element name, count, [(property, dtype or ('list', count dtype, item dtype))])], data offset)."""
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise UserError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    newline = raw.find(b"\n", end)
    offset = len(raw) if newline < 0 else newline + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()[1:]
    kind, elements = None, []
    for line in lines:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                kind = words[1]
            elif words[0] == "element" and int(words[2]) >= 0:
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and words[1] == "list":
                elements[-1][2].append((words[4], ("list", SCALAR_TYPES[words[2]], SCALAR_TYPES[words[3]])))
            elif words[0] == "property":
                elements[-1][2].append((words[2], SCALAR_TYPES[words[1]]))
            else:
                raise ValueError(line)
        except (IndexError, KeyError, ValueError):
            raise UserError(f"{path}: unreadable PLY header line {line.strip()!r}") from None
    if kind not in BYTE_ORDERS:
        raise UserError(f"{path}: unknown PLY format {kind!r} (expected one of {', '.join(BYTE_ORDERS)})")
    return kind, elements, offset


def _element_dtype(path: Path, name: str, properties, order: str) -> np.dtype:
    """The fixed-size record of an element (a face list read as count + 3 indices)."""
    fields = []
    for property_name, kind in properties:
        if isinstance(kind, tuple):
            if name != "face" or property_name not in FACE_LISTS or len(properties) != 1:
                raise UserError(f"{path}: list property {property_name!r} of element {name!r} is not supported "
                                f"(only a face element with one vertex_indices list)")
            fields += [("count", order + kind[1]), ("indices", order + kind[2], (3,))]
        else:
            fields.append((property_name, order + kind))
    return np.dtype(fields)


def _ascii_table(tokens: list[str], start: int, count: int, dtype: np.dtype) -> tuple[np.ndarray, int]:
    """``count`` records of ``dtype`` from whitespace-separated tokens; returns (table, next token)."""
    widths = [max(1, int(np.prod(dtype[field].shape))) for field in dtype.names]
    stop = start + count * sum(widths)
    if stop > len(tokens):
        raise ValueError(f"{count} records need {stop - start} numbers, found {len(tokens) - start}")
    values = np.asarray(tokens[start:stop], dtype=np.float64).reshape(count, sum(widths))
    table = np.empty(count, dtype=dtype)
    column = 0
    for field, width in zip(dtype.names, widths):
        table[field] = values[:, column:column + width].reshape((count, *dtype[field].shape))
        column += width
    return table, stop


def read(path: str | Path) -> Mesh:
    """Read a triangle mesh (see the module docstring). Normals are zero when the file has
    none; colours are None when it has no red, green, blue."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: mesh file not found")
    raw = path.read_bytes()
    kind, elements, offset = _parse_header(path, raw)
    order = BYTE_ORDERS[kind]
    names = [name for name, _, _ in elements]
    if names[:2] != ["vertex", "face"]:
        raise UserError(f"{path}: expects elements vertex then face first, found {', '.join(names) or 'none'}")
    tokens = raw[offset:].decode("ascii", errors="replace").split() if kind == "ascii" else None
    tables, position = {}, offset if tokens is None else 0
    for name, count, properties in elements[:2]:
        dtype = _element_dtype(path, name, properties, order)
        try:
            if tokens is None:
                tables[name] = np.frombuffer(raw, dtype=dtype, count=count, offset=position)
                position += count * dtype.itemsize
            else:
                tables[name], position = _ascii_table(tokens, position, count, dtype)
        except ValueError as error:
            raise UserError(f"{path}: the {name} data is cut short or damaged ({files.first_line(error)})") from None
    return _mesh(path, tables["vertex"], tables["face"])


def _mesh(path: Path, vertex: np.ndarray, face: np.ndarray) -> Mesh:
    for axis in "xyz":
        if axis not in vertex.dtype.names:
            raise UserError(f"{path}: vertices lack property {axis!r}")
    if len(face) and not np.all(face["count"] == 3):
        raise UserError(f"{path}: only triangle meshes are supported (found faces of {int(face['count'].max())} "
                        "vertices)")
    vertices = np.stack([vertex[axis] for axis in "xyz"], axis=1).astype(np.float32)
    faces = np.asarray(face["indices"], dtype=np.int64)
    if not np.all(np.isfinite(vertices)):
        raise UserError(f"{path}: vertex positions are not all finite")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise UserError(f"{path}: face indices outside 0 .. {len(vertices) - 1}")
    normals = (np.stack([vertex[name] for name in ("nx", "ny", "nz")], axis=1).astype(np.float32)
               if {"nx", "ny", "nz"} <= set(vertex.dtype.names) else np.zeros_like(vertices))
    colours = (np.stack([vertex[name] for name in ("red", "green", "blue")], axis=1).astype(np.uint8)
               if {"red", "green", "blue"} <= set(vertex.dtype.names) else None)
    return Mesh(vertices, faces.astype(np.int32), normals, colours)

