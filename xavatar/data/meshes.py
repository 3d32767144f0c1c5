"""Plain textured meshes (``.ply`` with vertex colours, ``.obj`` + texture) as scans.

Our subject layout stores a scan's colour in a texture atlas.  A vertex-coloured mesh gets an
atlas with one texel per vertex and uvs at those texel centres, so that baking the atlas at the
uvs (:func:`xavatar.data.xhumans.bake_vertex_colors`) returns exactly the vertex colours.
"""

import math
from pathlib import Path

import numpy as np

from xavatar.data.xhumans import ScanMesh
from xavatar.errors import DataError

MESH_SUFFIXES = (".ply", ".obj")


def read_colored_mesh(path: str | Path) -> tuple[ScanMesh, np.ndarray | None]:
    """A mesh file → (ScanMesh, per-vertex colours (V, 3) uint8 or None when it has none).

    Texture-mapped meshes are converted to vertex colours (trimesh samples the texture at each
    vertex's uv).  A file that is not a triangle mesh is a :class:`DataError`."""
    import trimesh

    path = Path(path)
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise DataError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise DataError(f"{path}: not a triangle mesh")
    vertices = np.asarray(mesh.vertices, np.float32)
    if not np.isfinite(vertices).all():
        raise DataError(f"{path}: vertices contain NaN/inf")
    colors = None
    if mesh.visual.kind == "texture":
        colors = np.asarray(mesh.visual.to_color().vertex_colors)[:, :3].astype(np.uint8)
    elif mesh.visual.kind == "vertex":
        colors = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.uint8)
    normals = np.asarray(mesh.vertex_normals, np.float32)
    return ScanMesh(vertices, np.asarray(mesh.faces, np.int64), normals, None), colors


def vertex_color_atlas(colors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex colours (V, 3) uint8 → uvs (V, 2) and an (S, S, 3) uint8 atlas with one texel
    per vertex, S = ⌈√V⌉ (v up: row 0 is v = 1, as the X-Humans atlases)."""
    n = len(colors)
    side = max(2, math.ceil(math.sqrt(n)))
    idx = np.arange(n)
    col, row = idx % side, idx // side
    atlas = np.zeros((side, side, 3), np.uint8)
    atlas[row, col] = colors[:, :3]
    uvs = np.stack([col / (side - 1), 1.0 - row / (side - 1)], axis=1).astype(np.float32)
    return uvs, atlas
