"""Settings of ``xavatar register`` (light: the CLI imports it to build its flags)."""

from dataclasses import dataclass


@dataclass
class RegisterConfig:
    """Settings of ``xavatar register``."""

    views: int = 8
    """Virtual cameras on a ring around each scan."""
    image_height: int = 960
    """Render height in pixels (width 9/16 of it); MediaPipe gains nothing above ~960."""
    iou_threshold: float = 0.3
    """Per view, both hands are dropped when their boxes overlap more than this (seed §1)."""
    max_error_px: float = 20.0
    """A view whose reprojection error for a landmark exceeds this (pixels at
    ``image_height``) is dropped for it; the views within it are weighted by a Cauchy loss
    of half this scale.  MediaPipe's body joints scatter by 5–20 px at 960 px."""
    shape_frames: int = 4
    """Frames used to estimate the shape (from --shape-from, else the first frames)."""
    shape_rounds: int = 8
    """At most this many re-linearisations of the shape model during shape estimation."""
    shape_tolerance: float = 0.03
    """Shape estimation stops after a round that lowers its energy by less than this
    fraction."""
    iterations: float = 1.0
    """Scale of every stage's iteration count (0.5: faster, less accurate)."""
    warm_iterations: float = 0.6
    """Further scale of the stages of frames that start from the previous frame."""
    warm_detail_iterations: float = 1.0
    """Scale of the hands, face and expression stages of frames that start from the previous
    frame (the other stages: ``warm_iterations``).  Fingers and expressions move more between
    frames than the body does; at 0.6 the hands of a test take of the quick demo subject
    drifted from 0.2 mm (its first frame, fitted cold) to 0.8–1.9 mm vertex error."""
    finger_search: bool = True
    """Before the hands stage, try a few curls per finger against the scan's hand region and
    keep the best (:mod:`xavatar.fitting.hands`): detectors' fingers on curled hands are often
    centimetres off, and gradient steps do not leave the basin they choose."""
    hand_landmark_weight: float = 0.5
    """Weight of the hand landmarks in the hands and face stages (body landmarks: 1).  Low:
    there the scan around the hand knows the fingers better than the detector (measured on
    the minimal synthetic subject: hand vertex error 14.9 / 13.4 mm at 3.0, 7.3 / 8.9 at 0.5
    with the hand Chamfer below)."""
    face_landmark_weight: float = 0.1
    """Weight of the face landmarks in the face stage (before ``surface_landmark_weight``;
    body landmarks: 1).  Low: on the face the scan knows the expression better than the
    detector's face mesh.  Measured (quick demo subject, 8 frames of a train take, clothing
    thickness on): face vertex error 3.94 / 2.00 / 1.02 / 0.65 mm (after a rigid alignment
    1.57 / 0.99 / 0.69 / 0.55) at 10 / 3 / 1 / 0.1."""
    surface_landmark_weight: float = 0.1
    """Scale of the landmark weights in the per-frame stages that also fit the scan (surface,
    hands, face).  Low: where the scan is skin it knows the pose better than the detector
    (measured at the true shape, minimal subject: body / face vertex error 6.6 / 4.2 mm at
    1.0, 4.1 / 2.2 at 0.1; the skirt subject's body joints 13.2 → 14.4 mm, face landmarks
    6.5 → 3.1 mm)."""
    clothing_sigma_cm: float | None = 0.5
    """Robust scale (cm) of the per-frame surface residuals on the clothing side (scan
    outside the body) where the clothing's thickness is not known (loose clothing such as a
    skirt away from the legs, or every vertex with ``clothing_thickness`` off); None: the
    stage's own scale both ways.  Clothing then stops pulling the body outwards.  Measured
    (skirt-and-shirt subject, 4 frames, true shape, from the true pose, surface stages only):
    10.3 mm body-vertex error without it, 4.7 mm with 0.5.  Alone it leaves the body free to
    float inside a tight garment (from the usual start 15.4 → 12.3 mm; on bare skin,
    minimal subject, 4.1 → 5.6 mm); with ``clothing_thickness`` it only acts on loose
    clothing."""
    clothing_thickness: bool = True
    """Fit the body a tight garment's thickness inside the scan instead of pulling it out to
    the cloth (:func:`~xavatar.fitting.fit.clothing_thickness`: the median depth of the
    scan outside the body over the frames fitted so far, per ring round each limb; the
    first frame is fitted again once it is known); clothing more than 4 cm out stays
    one-sided at ``clothing_sigma_cm``.  Measured on the quick demo's subject (shirt 2.5 cm,
    trousers 1.3 cm, skirt), 8 frames of a train take: body-vertex error 12.6 → 5.8 mm,
    frame-to-frame change 5.3 → 2.9 mm."""
    recalibrate_frames: int = 8
    """Re-make the landmark definitions from this many fitted frames of the subject (the
    first of its first take) before registering every frame (0: keep the canonical
    calibration); see :func:`~xavatar.register.calibrate.recalibrate_landmarks`.  Measured
    as above with the clothing thickness: body 5.9 → 4.9 mm, head 2.2 → 1.1 mm (8 frames; 60
    frames: head 3.6 → 1.8 mm with the thickness, docs/registration.md).  The
    fits it learns from must be good: at the test suite's few iterations it learns their
    errors."""
    hand_surface: float = 2.0
    """Weight of the hand-region Chamfer term in the hands and face stages (0: off)."""
    face_surface: float = 2.0
    """Weight of the face-region Chamfer term in the face stage (0: off): on bare skin the
    point-to-point pairs pin the expression, which the point-to-plane terms let slide.
    Measured (quick demo subject, 8 frames of a train take): face vertex error 0.65 → 0.32
    mm (with the face stage's expression prior 1e-3; without the term a weaker prior lets
    unseen facial actions drift, 1.09 mm)."""
    cold_face_iterations: float = 3.0
    """The face stage of a take's first frame (no previous frame to start from) runs this
    many times its iterations: the expression starts neutral, and a strong first expression
    left short is carried for several warm frames (quick demo subject, first 4 frames of a
    test take: face vertex error 3.1 / 2.2 / 1.4 / 0.8 mm; with ×3 and the expression stage
    1.7 / 1.5 / 0.9 / 0.4)."""
    backward_frames: int = 3
    """After a take's first ``backward_frames + 1`` frames, fit each of its first
    ``backward_frames`` again, last to first, each from the frame after it, and keep whichever
    of the two fits has the lower energy (0: off).  The forward fits of a take's first frames
    start cold or from a cold neighbour and carry a strong first expression for several
    frames; the frames after them are in steady state."""
    backward_iterations: float = 1.0
    """Scale of the stages of a frame fitted again backwards (as ``warm_iterations``; a cold
    frame's 1).  First 3 frames of a test take of the quick demo subject, face / left hand /
    right hand vertex error (mm): forward 1.65 / 0.21 / 0.15, 1.48 / 0.47 / 0.60, 0.95 / 0.40 /
    0.40; swept at 0.6: 0.26 / 0.38 / 0.43, 0.40 / 0.52 / 0.56, 0.52 / 0.65 / 0.61; at 1.0:
    0.32 / 0.27 / 0.25, 0.25 / 0.24 / 0.28, 0.38 / 0.35 / 0.37 (body 6.9 / 9.6 / 12.3 →
    5.5 / 6.2 / 9.3)."""
    surface_samples: int = 6000
    """Scan points of the scan → body term per frame."""
