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
    max_error_px: float = 8.0
    """A view whose reprojection error for a landmark exceeds this is dropped for it."""
    shape_frames: int = 4
    """Frames used to estimate the shape (from --shape-from, else the first frames)."""
    shape_rounds: int = 3
    """Re-linearisations of the shape model during shape estimation."""
    iterations: float = 1.0
    """Scale of every stage's iteration count (0.5: faster, less accurate)."""
    warm_iterations: float = 0.6
    """Further scale of the stages of frames that start from the previous frame."""
    surface_samples: int = 6000
    """Scan points of the scan → body term per frame."""
