"""2D whole-body landmark detection on rendered views, and the per-view hand filter.

One fixed landmark set, :data:`LANDMARKS` = 23 body points (a subset of MediaPipe pose) + 21
left-hand + 21 right-hand points (MediaPipe hand order) + a few named face-mesh points.  Left /
right always mean the subject's own side.  A detector turns an RGB image into a
:class:`Detection2D`: pixel coordinates (x right, y down, pixel centres at ``i + 0.5``, the
convention of :meth:`xavatar.render.Camera.project`) and a confidence per landmark, NaN / 0
where a landmark was not found.

:class:`MediapipeDetector` runs MediaPipe Holistic 0.10.21 (the optional ``register`` extra;
its models ship inside the wheel, so it works offline).  :func:`filter_hands` then drops hand
detections that cannot be trusted in a view: the two hands' boxes overlap (both hand crops
landed on one hand), or a hand lies far from the body's wrist of the same side.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from xavatar.errors import MissingDependencyError, RegistrationError

# ---- the landmark set --------------------------------------------------------------------

#: MediaPipe pose index of each body landmark (the 33-point pose minus the inner/outer eye
#: corners and the pinky / index / thumb points, which the hand model covers far better).
_POSE_INDEX: dict[str, int] = {
    "nose": 0,
    "left_eye": 2,
    "right_eye": 5,
    "left_ear": 7,
    "right_ear": 8,
    "mouth_left": 9,
    "mouth_right": 10,
    "left_shoulder": 11,
    "right_shoulder": 12,
    "left_elbow": 13,
    "right_elbow": 14,
    "left_wrist": 15,
    "right_wrist": 16,
    "left_hip": 23,
    "right_hip": 24,
    "left_knee": 25,
    "right_knee": 26,
    "left_ankle": 27,
    "right_ankle": 28,
    "left_heel": 29,
    "right_heel": 30,
    "left_foot_index": 31,
    "right_foot_index": 32,
}
BODY_LANDMARKS: tuple[str, ...] = tuple(_POSE_INDEX)
POSE_INDICES: np.ndarray = np.array(list(_POSE_INDEX.values()))

#: The 21 hand points in MediaPipe (= OpenPose) order.
HAND_POINTS: tuple[str, ...] = (
    "wrist",
    *(f"thumb_{p}" for p in ("cmc", "mcp", "ip", "tip")),
    *(f"{finger}_{p}" for finger in ("index", "middle", "ring", "pinky")
      for p in ("mcp", "pip", "dip", "tip")),
)  # fmt: skip
HAND_LANDMARKS: dict[str, tuple[str, ...]] = {
    side: tuple(f"{side}_hand_{p}" for p in HAND_POINTS) for side in ("left", "right")
}

#: Face-mesh vertex of each face landmark (478-point mesh of ``refine_face_landmarks=True``).
#: Chosen from the face-mesh connection sets of the mediapipe wheel (FACEMESH_LEFT_EYE /
#: RIGHT_EYE / LEFT_IRIS / RIGHT_IRIS / LIPS / LEFT_EYEBROW / RIGHT_EYEBROW / FACE_OVAL) plus
#: the nose tip (1) and the bridge between the eyes (168); left / right are the subject's.
_FACE_INDEX: dict[str, int] = {
    "face_right_eye_outer": 33,
    "face_right_eye_inner": 133,
    "face_left_eye_inner": 362,
    "face_left_eye_outer": 263,
    "face_right_iris": 468,
    "face_left_iris": 473,
    "face_right_brow_outer": 70,
    "face_right_brow_middle": 105,
    "face_right_brow_inner": 107,
    "face_left_brow_inner": 336,
    "face_left_brow_middle": 334,
    "face_left_brow_outer": 300,
    "face_nose_bridge": 168,
    "face_nose_tip": 1,
    "face_mouth_right": 61,
    "face_mouth_left": 291,
    "face_upper_lip_top": 0,
    "face_upper_lip_inner": 13,
    "face_lower_lip_inner": 14,
    "face_lower_lip_bottom": 17,
    "face_forehead": 10,
    "face_chin": 152,
    "face_right_cheek_contour": 234,
    "face_left_cheek_contour": 454,
}
FACE_LANDMARKS: tuple[str, ...] = tuple(_FACE_INDEX)
FACE_MESH_INDICES: np.ndarray = np.array(list(_FACE_INDEX.values()))

#: Every landmark, in the row order of :class:`Detection2D`.
LANDMARKS: tuple[str, ...] = (
    *BODY_LANDMARKS, *HAND_LANDMARKS["left"], *HAND_LANDMARKS["right"], *FACE_LANDMARKS
)  # fmt: skip
_sizes = {"body": len(BODY_LANDMARKS), "left_hand": len(HAND_POINTS),
          "right_hand": len(HAND_POINTS), "face": len(FACE_LANDMARKS)}  # fmt: skip
_starts = np.cumsum([0, *_sizes.values()])
#: {"body" | "left_hand" | "right_hand" | "face": (K,) indices into LANDMARKS}.
LANDMARK_GROUPS: dict[str, np.ndarray] = {
    g: np.arange(_starts[i], _starts[i + 1]) for i, g in enumerate(_sizes)
}
LANDMARK_INDEX: dict[str, int] = {n: i for i, n in enumerate(LANDMARKS)}

HAND_SIDES = ("left", "right")


# ---- detections --------------------------------------------------------------------------


def box_iou(a: np.ndarray | None, b: np.ndarray | None) -> float:
    """Intersection over union of two boxes (x0, y0, x1, y1); NaN when either is None."""
    if a is None or b is None:
        return float("nan")
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(w, 0.0) * max(h, 0.0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


@dataclass
class Detection2D:
    """The landmarks found in one image, in the order of :data:`LANDMARKS` (L of them).

    points: (L, 2) float pixels (x right, y down), NaN where absent.
    confidence: (L,) in [0, 1], 0 where absent.
    """

    points: np.ndarray
    confidence: np.ndarray

    def __post_init__(self) -> None:
        n = len(LANDMARKS)
        self.points = np.asarray(self.points, dtype=np.float64)
        self.confidence = np.asarray(self.confidence, dtype=np.float64)
        if self.points.shape != (n, 2) or self.confidence.shape != (n,):
            raise RegistrationError(
                f"a detection needs points ({n}, 2) and confidence ({n},), got "
                f"{self.points.shape} and {self.confidence.shape}"
            )
        conf = self.confidence
        if not np.isfinite(conf).all() or conf.min(initial=0) < 0 or conf.max(initial=0) > 1:
            raise RegistrationError("detection confidences must be finite and in [0, 1]")
        if (conf[~np.isfinite(self.points).all(1)] > 0).any():
            raise RegistrationError("a landmark without coordinates (NaN) must have confidence 0")

    @classmethod
    def empty(cls) -> Detection2D:
        """Nothing found."""
        n = len(LANDMARKS)
        return cls(np.full((n, 2), np.nan), np.zeros(n))

    def copy(self) -> Detection2D:
        return Detection2D(self.points.copy(), self.confidence.copy())

    def point(self, name: str) -> tuple[np.ndarray, float]:
        """(x, y) and confidence of the landmark called ``name``."""
        i = LANDMARK_INDEX[name]
        return self.points[i], float(self.confidence[i])

    def found(self, group: str, min_confidence: float = 0.05) -> int:
        """How many landmarks of ``group`` have a confidence above ``min_confidence``."""
        return int((self.confidence[LANDMARK_GROUPS[group]] > min_confidence).sum())

    def box(
        self, group: str, margin: float = 1.2, min_confidence: float = 0.05, min_size: float = 5.0
    ) -> np.ndarray | None:
        """Box (x0, y0, x1, y1) of a group's landmarks above ``min_confidence``: their min / max
        scaled by ``margin`` about its centre.  None with fewer than 2 such points or when the
        box's longer side is under ``min_size`` pixels (a flat hand seen edge-on has a thin
        box, which is still a usable detection, so only the longer side is tested)."""
        idx = LANDMARK_GROUPS[group]
        ok = self.confidence[idx] > min_confidence
        if ok.sum() < 2:
            return None
        pts = self.points[idx[ok]]
        lo, hi = pts.min(0), pts.max(0)
        centre, half = (lo + hi) / 2, (hi - lo) / 2 * margin
        if 2 * half.max() < min_size:
            return None
        return np.concatenate([centre - half, centre + half])

    def hand_box(self, side: str, **options) -> np.ndarray | None:
        """:meth:`box` of the ``"left"`` or ``"right"`` hand (the subject's side)."""
        if side not in HAND_SIDES:
            raise RegistrationError(f"hand side must be 'left' or 'right', got {side!r}")
        return self.box(f"{side}_hand", **options)

    def boxes(self, **options) -> dict[str, np.ndarray | None]:
        """:meth:`box` of every group: {"body", "left_hand", "right_hand", "face": box | None}."""
        return {g: self.box(g, **options) for g in LANDMARK_GROUPS}

    def drop(self, group: str) -> None:
        """Mark every landmark of ``group`` absent (NaN, confidence 0), in place."""
        idx = LANDMARK_GROUPS[group]
        self.points[idx] = np.nan
        self.confidence[idx] = 0.0


def detection_from_landmarks(
    width: int,
    height: int,
    pose: np.ndarray | None = None,
    left_hand: np.ndarray | None = None,
    right_hand: np.ndarray | None = None,
    face: np.ndarray | None = None,
) -> Detection2D:
    """Build a :class:`Detection2D` from MediaPipe-style normalised landmarks.

    pose: (33, 3) x, y in [0, 1] of the image and visibility, or None.  left_hand /
    right_hand: (21, ≥2) x, y, or None.  face: (468 | 478, ≥2) x, y, or None (the iris centres
    need the 478-point mesh; with 468 they are absent).  x is scaled by ``width`` and y by
    ``height``.  Confidence: the pose visibility (clipped to [0, 1]) for body points, 1 for every
    hand or face point found (MediaPipe gives no per-point score there), 0 where absent.
    """
    det = Detection2D.empty()
    scale = np.array([width, height], dtype=np.float64)

    def put(group: str, xy: np.ndarray, conf: np.ndarray) -> None:
        idx = LANDMARK_GROUPS[group]
        ok = np.isfinite(xy).all(1)
        det.points[idx[ok]] = xy[ok] * scale
        det.confidence[idx[ok]] = np.clip(np.nan_to_num(conf[ok]), 0.0, 1.0)

    if pose is not None:
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (33, 3):
            raise RegistrationError(f"pose landmarks must be (33, 3), got {pose.shape}")
        put("body", pose[POSE_INDICES, :2], pose[POSE_INDICES, 2])
    for side, hand in (("left", left_hand), ("right", right_hand)):
        if hand is not None:
            hand = np.asarray(hand, dtype=np.float64)
            if hand.ndim != 2 or hand.shape[0] != 21 or hand.shape[1] < 2:
                raise RegistrationError(f"{side} hand landmarks must be (21, 2+), got {hand.shape}")
            put(f"{side}_hand", hand[:, :2], np.ones(21))
    if face is not None:
        face = np.asarray(face, dtype=np.float64)
        if face.ndim != 2 or face.shape[0] < 468 or face.shape[1] < 2:
            raise RegistrationError(f"face landmarks must be (468 or 478, 2+), got {face.shape}")
        have = FACE_MESH_INDICES < face.shape[0]
        xy = np.full((len(FACE_LANDMARKS), 2), np.nan)
        xy[have] = face[FACE_MESH_INDICES[have], :2]
        put("face", xy, np.ones(len(FACE_LANDMARKS)))
    return det


# ---- the hand filter ---------------------------------------------------------------------


def filter_hands(
    det: Detection2D,
    iou_threshold: float = 0.3,
    max_wrist_distance: float = 1.0,
    margin: float = 1.2,
    min_confidence: float = 0.05,
) -> tuple[Detection2D, dict]:
    """Drop the hand detections of one view that cannot be trusted.

    * Both hands, when the IoU of their boxes (:meth:`Detection2D.hand_box`, ``margin``) is
      above ``iou_threshold``: the detector put both hand crops on the same hand.
    * One hand, when its box centre is farther from the body wrist of the same side than
      ``max_wrist_distance`` × the arm's reference length (the longer of the 2D forearm and
      upper arm, so that one limb pointing at the camera does not shrink it).  Skipped when
      the body wrist or both arm segments are missing.
    * One hand whose points give no box (fewer than 2 points, or smaller than 5 px).

    A dropped hand's points become NaN with confidence 0.  Returns the filtered copy and a
    report: ``{"iou": float (NaN without two boxes), "wrist_distance": {"left_hand": ratio,
    "right_hand": ratio} (NaN where not measured), "dropped": {"left_hand": reason, ...}}``
    with reasons "overlap", "far_from_wrist" or "no_box"; a hand that was not detected at all
    is not listed as dropped.
    """
    out = det.copy()
    groups = [f"{s}_hand" for s in HAND_SIDES]
    boxes = {g: det.box(g, margin=margin, min_confidence=min_confidence) for g in groups}
    dropped: dict[str, str] = {}
    for g in groups:
        if boxes[g] is None and det.found(g, min_confidence) > 0:
            dropped[g] = "no_box"
    iou = box_iou(boxes["left_hand"], boxes["right_hand"])
    if iou > iou_threshold:
        dropped.update({g: "overlap" for g in groups})
    ratios: dict[str, float] = {}
    for side, g in zip(HAND_SIDES, groups, strict=True):
        ratios[g] = float("nan")
        if boxes[g] is None:
            continue
        ratio = _wrist_ratio(det, side, (boxes[g][:2] + boxes[g][2:]) / 2, min_confidence)
        ratios[g] = ratio
        if ratio > max_wrist_distance and g not in dropped:
            dropped[g] = "far_from_wrist"
    for g in dropped:
        out.drop(g)
    return out, {"iou": iou, "wrist_distance": ratios, "dropped": dropped}


def _wrist_ratio(det: Detection2D, side: str, centre: np.ndarray, min_confidence: float) -> float:
    """Distance of ``centre`` from the body wrist of ``side`` over the arm's reference length."""

    def get(name: str) -> np.ndarray | None:
        xy, conf = det.point(f"{side}_{name}")
        return xy if conf > min_confidence and np.isfinite(xy).all() else None

    wrist, elbow, shoulder = get("wrist"), get("elbow"), get("shoulder")
    if wrist is None or elbow is None:
        return float("nan")
    length = float(np.linalg.norm(elbow - wrist))
    if shoulder is not None:
        length = max(length, float(np.linalg.norm(shoulder - elbow)))
    if length <= 0:
        return float("nan")
    return float(np.linalg.norm(centre - wrist) / length)


# ---- detectors ---------------------------------------------------------------------------


class Detector(Protocol):
    """Anything that finds :data:`LANDMARKS` in an image."""

    name: str

    def detect(self, image: np.ndarray) -> Detection2D:
        """image: (H, W, 3) uint8 RGB → the landmarks found in it."""
        ...


INSTALL_HINT = "pip install 'xavatar[register]'"


@contextlib.contextmanager
def _quiet_native_logs():
    """Silence MediaPipe's C++ log lines (TFLite / absl warnings written straight to file
    descriptor 2) for the duration of a call; Python-level errors still propagate."""
    if os.environ.get("XAVATAR_MEDIAPIPE_LOGS"):
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _import_holistic():
    """MediaPipe's legacy Holistic solution module, or a one-line error saying what to install."""
    try:
        from mediapipe.python.solutions import holistic
    except ModuleNotFoundError as e:
        if e.name is not None and e.name.split(".")[0] != "mediapipe":
            raise MissingDependencyError(
                f"mediapipe cannot be imported (missing module {e.name!r}): {INSTALL_HINT}"
            ) from None
        raise MissingDependencyError(f"mediapipe is not installed: {INSTALL_HINT}") from None
    except (ImportError, TypeError, AttributeError) as e:  # broken install, wrong protobuf
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise MissingDependencyError(
            f"mediapipe cannot be imported ({reason}): {INSTALL_HINT}"
        ) from None
    return holistic


def check_image(image: np.ndarray) -> np.ndarray:
    """A C-contiguous (H, W, 3) uint8 RGB image, or :class:`RegistrationError`."""
    if not isinstance(image, np.ndarray):
        raise RegistrationError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise RegistrationError(f"image must be (H, W, 3) RGB, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise RegistrationError(f"image must be uint8, got {image.dtype}")
    return np.ascontiguousarray(image)


def _landmark_array(landmarks, with_visibility: bool = False) -> np.ndarray | None:
    if landmarks is None:
        return None
    if with_visibility:
        return np.array([(p.x, p.y, p.visibility) for p in landmarks.landmark], dtype=np.float64)
    return np.array([(p.x, p.y) for p in landmarks.landmark], dtype=np.float64)


class MediapipeDetector:
    """MediaPipe Holistic (mediapipe 0.10.21, the ``register`` extra): pose, both hands and the
    478-point face mesh, offline (the models ship inside the wheel).

    Runs ``Holistic(static_image_mode=True, model_complexity=1, refine_face_landmarks=True)``
    with a **fresh instance per image**: a reused instance carries state between images and
    drifts by several pixels (upstream issue google-ai-edge/mediapipe#4981), a fresh one is
    deterministic.  ``model_complexity=1`` is the only pose model bundled in the wheel (0 and 2
    download theirs).  ``last_timing`` holds the seconds of the last call: ``init`` (building
    the graph), ``process`` and ``total``.
    """

    name = "mediapipe"

    def __init__(
        self,
        min_detection_confidence: float = 0.5,
        refine_face_landmarks: bool = True,
    ) -> None:
        self._holistic = _import_holistic()
        if not 0.0 <= min_detection_confidence <= 1.0:
            raise RegistrationError(
                f"min_detection_confidence must be in [0, 1], got {min_detection_confidence}"
            )
        self.min_detection_confidence = float(min_detection_confidence)
        self.refine_face_landmarks = bool(refine_face_landmarks)
        self.last_timing: dict[str, float] = {}

    def detect(self, image: np.ndarray) -> Detection2D:
        """image (H, W, 3) uint8 RGB → :class:`Detection2D` in pixels of that image."""
        image = check_image(image)
        height, width = image.shape[:2]
        start = time.perf_counter()
        with _quiet_native_logs(), self._holistic.Holistic(
            static_image_mode=True,
            model_complexity=1,
            smooth_landmarks=False,
            refine_face_landmarks=self.refine_face_landmarks,
            min_detection_confidence=self.min_detection_confidence,
        ) as model:
            built = time.perf_counter()
            result = model.process(image)
            processed = time.perf_counter()
        self.last_timing = {
            "init": built - start,
            "process": processed - built,
            "total": time.perf_counter() - start,
        }
        return detection_from_landmarks(
            width,
            height,
            pose=_landmark_array(result.pose_landmarks, with_visibility=True),
            left_hand=_landmark_array(result.left_hand_landmarks),
            right_hand=_landmark_array(result.right_hand_landmarks),
            face=_landmark_array(result.face_landmarks),
        )


def scan_key(vertices: np.ndarray) -> str:
    """Content key of a scan's vertices (how :class:`ProjectingDetector` knows the frame)."""
    import hashlib

    return hashlib.sha1(np.ascontiguousarray(vertices, np.float32).tobytes()).hexdigest()


class ProjectingDetector:
    """A detector for synthetic data with known 3D landmarks: projects them into each view.

    ``landmarks``: {:func:`scan_key` of a scan's vertices: (L, 3) world landmarks of that
    frame}.  The registration calls :meth:`set_view` (camera, scan vertices) before each
    :meth:`detect`; points behind the camera or outside the image are missing, the rest get
    Gaussian pixel noise ``noise_px`` and confidence 1.  Separates fitting accuracy from
    detector accuracy in tests and benchmarks.
    """

    name = "projection"

    def __init__(self, landmarks: dict[str, np.ndarray], noise_px: float = 0.0, seed: int = 0):
        self.landmarks = landmarks
        self.noise_px = float(noise_px)
        self.rng = np.random.default_rng(seed)
        self._view = None

    def set_view(self, camera, vertices: np.ndarray) -> None:
        key = scan_key(vertices)
        if key not in self.landmarks:
            raise RegistrationError("ProjectingDetector: no landmarks known for this scan")
        self._view = (camera, self.landmarks[key])

    def detect(self, image: np.ndarray) -> Detection2D:
        if self._view is None:
            raise RegistrationError("ProjectingDetector.detect needs set_view() first")
        camera, world = self._view
        uv, z = camera.project(world)
        uv = uv + self.rng.normal(0.0, self.noise_px, uv.shape) if self.noise_px > 0 else uv
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < camera.width)
        ok &= uv[:, 1] < camera.height
        points = np.where(ok[:, None], uv, np.nan)
        return Detection2D(points, ok.astype(np.float64))
