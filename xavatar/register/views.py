"""The virtual camera rig around a scan, and its renders (the detector's input)."""

import math

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from xavatar.render.camera import Camera, orbit_cameras
from xavatar.render.raycast import RenderOutput, render_mesh

#: Colour of untextured meshes (the canonical body when calibrating landmarks): a skin tone.
SKIN = (205, 165, 140)


def view_cameras(
    vertices: np.ndarray,
    count: int = 8,
    image_height: int = 960,
    image_width: int = 540,
    fov_deg: float = 30.0,
    fill: float = 0.85,
) -> list[Camera]:
    """``count`` cameras on a horizontal circle around the mesh's bounding-box centre, the
    first in front of the subject (+Z), all looking at the centre from a distance at which the
    subject's height fills ``fill`` of the image height."""
    lo, hi = vertices.min(0), vertices.max(0)
    center = (lo + hi) / 2
    half = max(
        (hi[1] - lo[1]) / 2, 0.5 * max(hi[0] - lo[0], hi[2] - lo[2]) * image_height / image_width
    )
    radius = half / fill / math.tan(math.radians(fov_deg) / 2) + (hi[2] - lo[2]) / 2
    k, ext = orbit_cameras(center, radius=radius, count=count, width=image_width,
                           height_px=image_height, fov_deg=fov_deg)  # fmt: skip
    return [Camera(k, e, image_width, image_height) for e in ext]


#: The shading normals of a scan are averaged over this many times each vertex's mean edge
#: length, within the bounds below (metres): about one ring of faces.
SHADING_RINGS = 1.0
SHADING_RADIUS = (0.002, 0.015)


def smooth_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals averaged (area-weighted) over the faces whose centroids lie
    within about one ring of each vertex, so that scanner noise does not shade as speckle.
    The radius follows the local edge length: a fixed 1.5 cm blurred the finely meshed face
    (MediaPipe's face landmarks 4 → 10 mm off).  Spatial rather than topological, so UV-seam
    duplicates get the same normal."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    edges = mesh.edges_unique
    length = mesh.edges_unique_length
    total = np.zeros(len(vertices))
    count = np.zeros(len(vertices))
    for k in (0, 1):
        np.add.at(total, edges[:, k], length)
        np.add.at(count, edges[:, k], 1)
    radius = np.clip(SHADING_RINGS * total / np.maximum(count, 1), *SHADING_RADIUS)
    weighted = mesh.face_normals * mesh.area_faces[:, None]
    near = cKDTree(mesh.triangles_center).query_ball_point(vertices, radius)
    sizes = np.fromiter((len(n) for n in near), int, len(near))
    out = np.asarray(mesh.vertex_normals, np.float64).copy()
    has = sizes > 0  # else the vertex keeps its own normal
    if has.any():  # one segmented sum over all neighbour lists
        flat = np.concatenate([n for n in near if n]).astype(int)
        starts = np.concatenate([[0], np.cumsum(sizes[has])[:-1]])
        out[has] = np.add.reduceat(weighted[flat], starts, axis=0)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def render_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    cameras: list[Camera],
    vertex_colors: np.ndarray | None = None,
    face_uvs: np.ndarray | None = None,
    atlas: np.ndarray | None = None,
) -> list[RenderOutput]:
    """Lambert-shaded renders of a mesh (atlas colours if given, else vertex colours, else
    skin); shading gives the detector the shape cues a flat albedo lacks.  Shaded smoothly
    with :func:`smooth_normals`: with flat shading, 2 mm of scanner noise turned the skin into
    speckle on which MediaPipe found the hands in 0–1 of 8 views and the face in 1–2."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    normals = smooth_normals(np.asarray(vertices, np.float64), np.asarray(faces))
    if vertex_colors is None and atlas is None:
        vertex_colors = np.broadcast_to(np.array(SKIN, np.uint8), (len(vertices), 3))
    white = (255, 255, 255)
    return [render_mesh(mesh, cam, vertex_colors=vertex_colors, face_uvs=face_uvs, atlas=atlas,
                        shading="lambert", background=white, shading_normals=normals)
            for cam in cameras]  # fmt: skip
