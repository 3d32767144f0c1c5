"""The virtual camera rig around a scan, and its renders (the detector's input)."""

import math

import numpy as np
import trimesh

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


def render_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    cameras: list[Camera],
    vertex_colors: np.ndarray | None = None,
    face_uvs: np.ndarray | None = None,
    atlas: np.ndarray | None = None,
) -> list[RenderOutput]:
    """Lambert-shaded renders of a mesh (atlas colours if given, else vertex colours, else
    skin); shading gives the detector the shape cues a flat albedo lacks."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if vertex_colors is None and atlas is None:
        vertex_colors = np.broadcast_to(np.array(SKIN, np.uint8), (len(vertices), 3))
    white = (255, 255, 255)
    return [render_mesh(mesh, cam, vertex_colors=vertex_colors, face_uvs=face_uvs, atlas=atlas,
                        shading="lambert", background=white) for cam in cameras]  # fmt: skip
