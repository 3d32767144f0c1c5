"""3D landmarks of one mesh: render the views, detect in each, filter the hands, triangulate,
drop views in which a point is hidden behind the surface, triangulate again."""

import time
from dataclasses import dataclass

import numpy as np

from xavatar.register.detect import LANDMARK_GROUPS, LANDMARKS, Detector, filter_hands
from xavatar.register.triangulate import projection_matrix, triangulate, visible_in
from xavatar.render.camera import Camera
from xavatar.render.raycast import RenderOutput

#: Landmarks whose views are gated by the rendered depth: the face (MediaPipe reports a face on
#: the back of the head with full visibility).  Joints of the body and hands are not gated: a
#: detector's guess of an occluded elbow or hip is usually within a few centimetres, and
#: dropping those views left hips and elbows with two nearly opposite views (measured: body
#: landmarks 27 → 25 mm mean error without the gate on them).
DEPTH_GATED: np.ndarray = np.array(
    [
        n.startswith(("face_", "nose", "left_eye", "right_eye", "left_ear", "right_ear", "mouth_"))
        for n in LANDMARKS
    ]
)


@dataclass
class Located:
    """points (L, 3) world (NaN = not found), confidence (L,), error_px (L,) mean reprojection
    error, and a report: landmarks found per group, hand views kept, seconds per step."""

    points: np.ndarray
    confidence: np.ndarray
    error_px: np.ndarray
    report: dict


def locate_landmarks(
    renders: list[RenderOutput],
    cameras: list[Camera],
    detector: Detector,
    vertices: np.ndarray | None = None,
    iou_threshold: float = 0.3,
    max_error_px: float = 20.0,
    occlusion_tolerance: float = 0.1,
) -> Located:
    """Landmarks of :data:`~xavatar.register.detect.LANDMARKS` in 3D from rendered views of
    the mesh with ``vertices`` (given to detectors that have a ``set_view`` hook)."""
    t0 = time.perf_counter()
    detections, hand_reports = [], []
    set_view = getattr(detector, "set_view", None)  # detectors that need the view (synthetic)
    for cam, r in zip(cameras, renders, strict=True):
        if set_view is not None:
            set_view(cam, vertices)
        det, rep = filter_hands(detector.detect(r.color), iou_threshold=iou_threshold)
        detections.append(det)
        hand_reports.append(rep)
    t1 = time.perf_counter()
    pts = np.stack([d.points for d in detections])  # (V, L, 2)
    conf = np.stack([d.confidence for d in detections])
    proj = np.stack([projection_matrix(c) for c in cameras])
    first = triangulate(pts, conf, proj, max_error_px=max_error_px)
    # a detector happily reports the face on the back of the head: gate by the rendered depth
    seen = visible_in(first.points, cameras, [r.depth for r in renders], occlusion_tolerance)
    keep = seen | ~np.isfinite(first.points).all(1) | ~DEPTH_GATED
    final = triangulate(pts, conf * keep, proj, max_error_px=max_error_px)
    t2 = time.perf_counter()
    found = {
        g: int(np.isfinite(final.points[idx]).all(1).sum()) for g, idx in LANDMARK_GROUPS.items()
    }
    kept = {side: int(sum(1 for rep in hand_reports if side not in rep["dropped"]))
            for side in ("left_hand", "right_hand")}  # fmt: skip
    detected = {g: int(sum(d.found(g) > 0 for d in detections)) for g in LANDMARK_GROUPS}
    err = final.error_px[np.isfinite(final.error_px)]
    report = {
        "landmarks": found, "of": {g: len(idx) for g, idx in LANDMARK_GROUPS.items()},
        "views": len(cameras), "views_detected": detected, "hand_views_kept": kept,
        "reprojection_px": round(float(err.mean()), 3) if len(err) else None,
        "seconds_detect": round(t1 - t0, 3), "seconds_triangulate": round(t2 - t1, 3),
    }  # fmt: skip
    assert len(LANDMARKS) == pts.shape[1]
    return Located(final.points, final.confidence, final.error_px, report)
