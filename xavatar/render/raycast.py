"""Ray-cast rendering of triangle meshes on the CPU (Embree through trimesh, no display/GPU)."""

from dataclasses import dataclass

import numpy as np
import trimesh

from xavatar.errors import XAvatarError
from xavatar.render.camera import Camera


@dataclass
class RenderOutput:
    """color (H, W, 3) uint8 · depth (H, W) float32 camera z in metres, 0 = background ·
    normal (H, W, 3) float32 world-frame unit normals facing the camera, 0 = background ·
    mask (H, W) bool."""

    color: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    mask: np.ndarray


def _intersector(mesh: trimesh.Trimesh):
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        return RayMeshIntersector(mesh)
    except Exception:  # embreex missing: trimesh's pure-python fallback (slow, needs rtree)
        return mesh.ray


def sample_atlas(atlas: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an (H, W, 3) uint8 texture atlas at uv (N, 2) in [0, 1], v up
    (row 0 of the image is v = 1, the OBJ/X-Humans convention) → (N, 3) float in [0, 255]."""
    h, w = atlas.shape[:2]
    x = np.clip(uv[:, 0], 0, 1) * (w - 1)
    y = (1 - np.clip(uv[:, 1], 0, 1)) * (h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    a = atlas.astype(np.float32)
    top = a[y0, x0] * (1 - fx) + a[y0, x1] * fx
    bottom = a[y1, x0] * (1 - fx) + a[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def render_mesh(
    mesh: trimesh.Trimesh,
    camera: Camera,
    vertex_colors: np.ndarray | None = None,
    face_uvs: np.ndarray | None = None,
    atlas: np.ndarray | None = None,
    shading: str = "none",
    background: tuple[int, int, int] = (0, 0, 0),
    shading_normals: np.ndarray | None = None,
) -> RenderOutput:
    """Render one view of ``mesh``.

    Colour comes from ``atlas`` sampled at ``face_uvs`` (F, 3, 2) if both are given, else from
    ``vertex_colors`` (V, 3|4) uint8 (default: the mesh's own vertex colours, else grey), both
    interpolated barycentrically.  ``shading``: "none" (albedo, what RGB-D training wants) or
    "lambert" (headlight, for looking at results), from the face normals or, if given, from
    ``shading_normals`` (V, 3) interpolated barycentrically (smooth shading).  The returned
    ``normal`` is always the face normal.
    """
    if shading not in ("none", "lambert"):
        raise XAvatarError(f"unknown shading {shading!r}; use 'none' or 'lambert'")
    origins, dirs = camera.pixel_rays()
    tri, ray, loc = _intersector(mesh).intersects_id(
        origins, dirs, multiple_hits=False, return_locations=True
    )
    h, w = camera.height, camera.width
    color = np.empty((h * w, 3), np.uint8)
    color[:] = background
    depth = np.zeros(h * w, np.float32)
    normal = np.zeros((h * w, 3), np.float32)
    mask = np.zeros(h * w, bool)
    if len(ray):
        bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], loc)
        if face_uvs is not None and atlas is not None:
            uv = (face_uvs[tri] * bary[:, :, None]).sum(1)
            rgb = sample_atlas(atlas, uv)
        else:
            vc = vertex_colors
            if vc is None:
                vc = (
                    mesh.visual.vertex_colors
                    if mesh.visual.kind == "vertex"
                    else np.full((len(mesh.vertices), 3), 180, np.uint8)
                )
            vc = np.asarray(vc)[:, :3].astype(np.float32)
            rgb = (vc[mesh.faces[tri]] * bary[:, :, None]).sum(1)
        n = mesh.face_normals[tri]
        n = np.where((np.einsum("ij,ij->i", n, dirs[ray]) > 0)[:, None], -n, n)
        if shading == "lambert":
            sn = n
            if shading_normals is not None:
                sn = (np.asarray(shading_normals)[mesh.faces[tri]] * bary[:, :, None]).sum(1)
                sn = sn / np.maximum(np.linalg.norm(sn, axis=1, keepdims=True), 1e-12)
            rgb = rgb * (0.25 + 0.75 * np.abs(np.einsum("ij,ij->i", sn, dirs[ray])))[:, None]
        color[ray] = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
        cam = loc @ camera.extrinsic[:3, :3].T + camera.extrinsic[:3, 3]
        depth[ray] = cam[:, 2]
        normal[ray] = n
        mask[ray] = True
    return RenderOutput(
        color.reshape(h, w, 3), depth.reshape(h, w), normal.reshape(h, w, 3), mask.reshape(h, w)
    )
