"""Image metrics of the avatars' texture: what Tab. 7's geometry metrics cannot see.

Per test frame the prediction (its vertex colours) and the ground-truth scan (its texture
atlas) are rendered unshaded — albedo, no lighting — from the same fixed cameras: ``views``
cameras on a horizontal circle around the scan (front first), looking at its centre.  Per view:

* **PSNR** (dB, peak 255) over the pixels in the union of the two silhouettes (a pixel only
  one of them covers compares a colour with the black background, so silhouette errors
  count too);
* **SSIM** (scikit-image, 7-pixel window, over the colour channels), its map averaged over
  the same pixels;
* **PSNR overlap**: PSNR over the pixels both silhouettes cover — the texture alone, where
  the union PSNR also counts every silhouette error against the background.

``hands`` and ``face`` are the same measures in crops around the projections of the frame's
registration vertices of those parts (padded 15 %; a crop under 16 pixels a side, or outside
the image, is skipped — NaN when every view skips it).  Hands average left and right.  A part
behind the body in some view shows what covers it in both renders: the crop still compares
like with like.  Per-frame values are the means over the views.
"""

import math

import numpy as np
import trimesh
from skimage.metrics import structural_similarity

from xavatar.body.parts import PartLabel
from xavatar.render.camera import Camera, look_at
from xavatar.render.raycast import render_mesh

IMAGE_METRICS = ("psnr", "ssim", "psnr_overlap")
IMAGE_PARTS = ("all", "hands", "face")
#: Smallest crop side (pixels) that is measured (SSIM needs 7; fewer pixels say little).
MIN_CROP = 16
#: Labels of the face crop's region (eyes and mouth lie inside the face's box anyway).
FACE_CROP_LABELS = (PartLabel.FACE, PartLabel.EYES_MOUTH)


def evaluation_cameras(bounds: np.ndarray, views: int = 4, size: int = 512) -> list[Camera]:
    """``views`` square cameras (``size`` px) on a circle around the box ``bounds`` (2, 3),
    front (+z) first, each framing the whole box with a 30° field of view: at distance
    r + max(h, r) / tan 15° from the centre, with r the box's horizontal half-diagonal and h
    its half-height, the box fits every view of the circle."""
    if views < 1 or size < 32:
        raise ValueError(f"need ≥ 1 view of ≥ 32 px, got {views} views of {size} px")
    bounds = np.asarray(bounds, float)
    center = bounds.mean(0)
    ext = bounds[1] - bounds[0]
    r, h = math.hypot(ext[0], ext[2]) / 2, ext[1] / 2
    fov = math.radians(30.0)
    dist = (r + max(h, r) / math.tan(fov / 2)) * 1.02
    f = (size / 2) / math.tan(fov / 2)
    k = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    cams = []
    for i in range(views):
        a = 2 * math.pi * i / views
        eye = center + dist * np.array([math.sin(a), 0.0, math.cos(a)])
        cams.append(Camera(k, look_at(eye, center), size, size))
    return cams


def masked_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB, peak 255) of uint8 images a, b (H, W, 3) over the pixels of mask (H, W);
    NaN for an empty mask, inf for identical pixels."""
    if not mask.any():
        return float("nan")
    diff = a[mask].astype(np.float64) - b[mask].astype(np.float64)
    mse = float(np.mean(diff**2))
    return float("inf") if mse == 0 else 10 * math.log10(255.0**2 / mse)


def masked_ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Mean SSIM of uint8 images a, b (H, W, 3) over mask (H, W) (the full SSIM map of the
    whole images, averaged where the mask is set); NaN for an empty mask or tiny images."""
    if not mask.any() or min(a.shape[:2]) < 7:
        return float("nan")
    _, ssim_map = structural_similarity(a, b, channel_axis=-1, data_range=255, full=True)
    return float(ssim_map.mean(-1)[mask].mean())


def part_crop(camera: Camera, points: np.ndarray, pad: float = 0.15) -> tuple[slice, slice] | None:
    """Pixel rows/columns around the projections of points (N, 3), padded by ``pad`` of the
    box size, clipped to the image; None when under MIN_CROP pixels a side or behind the
    camera."""
    if len(points) == 0:
        return None
    uv, z = camera.project(points)
    if (z <= 0).any():
        return None
    lo, hi = uv.min(0), uv.max(0)
    margin = pad * (hi - lo).max()
    x0, y0 = np.floor(np.maximum(lo - margin, 0)).astype(int)
    x1, y1 = np.ceil(np.minimum(hi + margin, [camera.width, camera.height])).astype(int)
    if x1 - x0 < MIN_CROP or y1 - y0 < MIN_CROP:
        return None
    return slice(y0, y1), slice(x0, x1)


def render_albedo(mesh: trimesh.Trimesh, camera: Camera, atlas: np.ndarray | None = None,
                  uvs: np.ndarray | None = None):  # fmt: skip
    """Unshaded render on black: from the atlas at per-vertex ``uvs`` (V, 2) if given (a
    scan), else from the mesh's vertex colours (a prediction)."""
    face_uvs = uvs[np.asarray(mesh.faces)] if uvs is not None and atlas is not None else None
    return render_mesh(mesh, camera, face_uvs=face_uvs, atlas=atlas, shading="none")


def frame_image_metrics(pred: trimesh.Trimesh, gt: trimesh.Trimesh, gt_atlas: np.ndarray | None,
                        gt_uvs: np.ndarray | None, registration: np.ndarray | None,
                        labels: np.ndarray | None, views: int = 4,
                        size: int = 512) -> dict[str, float]:  # fmt: skip
    """PSNR and SSIM of one frame (keys ``<part>/psnr``, ``<part>/ssim``), means over the
    views.  ``gt`` is rendered from ``gt_atlas`` at ``gt_uvs`` when both are given, else from
    its vertex colours (its vertices must be those the uvs belong to: load it with
    ``process=False``, or merged seam vertices scramble the texture); ``registration`` (V, 3)
    and its vertex ``labels`` (V,) place the hand and face crops (without them those are
    NaN)."""
    if gt_uvs is not None and len(gt_uvs) != len(gt.vertices):
        raise ValueError(f"{len(gt_uvs)} uvs for {len(gt.vertices)} scan vertices")
    cams = evaluation_cameras(gt.bounds, views, size)
    parts: dict[str, list[np.ndarray]] = {"hands": [], "face": []}
    if registration is not None and labels is not None:
        parts["hands"] = [registration[labels == h]
                          for h in (PartLabel.LEFT_HAND, PartLabel.RIGHT_HAND)]  # fmt: skip
        parts["face"] = [registration[np.isin(labels, FACE_CROP_LABELS)]]
    scores: dict[str, list[float]] = {f"{p}/{m}": [] for p in IMAGE_PARTS for m in IMAGE_METRICS}
    for cam in cams:
        a = render_albedo(pred, cam)
        b = render_albedo(gt, cam, gt_atlas, gt_uvs)
        union, overlap = a.mask | b.mask, a.mask & b.mask
        scores["all/psnr"].append(masked_psnr(a.color, b.color, union))
        scores["all/ssim"].append(masked_ssim(a.color, b.color, union))
        scores["all/psnr_overlap"].append(masked_psnr(a.color, b.color, overlap))
        for part, point_sets in parts.items():
            for pts in point_sets:
                crop = part_crop(cam, pts)
                if crop is None:
                    continue
                m = union[crop]
                scores[f"{part}/psnr"].append(masked_psnr(a.color[crop], b.color[crop], m))
                scores[f"{part}/ssim"].append(masked_ssim(a.color[crop], b.color[crop], m))
                scores[f"{part}/psnr_overlap"].append(
                    masked_psnr(a.color[crop], b.color[crop], overlap[crop])
                )
    out = {}
    for k, v in scores.items():
        v = np.asarray(v, float)
        v = v[~np.isnan(v)]
        out[k] = float(np.mean(np.minimum(v, 100.0))) if len(v) else float("nan")
    return out


def crop_sheet(tiles: list[tuple[str, trimesh.Trimesh, np.ndarray | None, np.ndarray | None]],
               registration: np.ndarray, labels: np.ndarray, size: int = 1024,
               tile: int = 192) -> np.ndarray:  # fmt: skip
    """One image (uint8) of face and right-hand close-ups, a column per tile: (caption, mesh,
    atlas or None, per-vertex uvs or None) — unshaded front views of ``size``² as the
    texture metrics see them, each crop resized to ``tile``² (nearest pixel)."""
    from PIL import Image, ImageDraw

    cam = evaluation_cameras(tiles[0][1].bounds, 1, size)[0]
    regions = [registration[np.isin(labels, FACE_CROP_LABELS)],
               registration[labels == PartLabel.RIGHT_HAND]]  # fmt: skip
    crops = [part_crop(cam, pts) for pts in regions]
    columns = []
    for caption, mesh, atlas, uvs in tiles:
        color = render_albedo(mesh, cam, atlas, uvs).color
        cells = []
        for crop in crops:
            img = np.zeros((tile, tile, 3), np.uint8)
            if crop is not None:
                img = np.asarray(Image.fromarray(color[crop]).resize((tile, tile), Image.NEAREST))
            cells.append(img)
        head = Image.new("RGB", (tile, 20), (255, 255, 255))
        ImageDraw.Draw(head).text((4, 4), caption, fill=(0, 0, 0))
        columns.append(np.concatenate([np.asarray(head), *cells], axis=0))
    return np.concatenate(columns, axis=1)
