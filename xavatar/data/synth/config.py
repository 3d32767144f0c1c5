"""Options of ``xavatar synth`` (kept free of heavy imports so the CLI starts fast)."""

from dataclasses import dataclass


@dataclass
class SynthConfig:
    """Options of a synthetic subject (defaults: a 2-core-CPU-sized subject, ~100 frames)."""

    seed: int = 0
    """Random seed; the same seed gives the same subject, byte for byte."""
    minimal: bool = False
    """Minimally clothed: the scan is the body surface itself (no clothes or hair)."""
    phenotype: tuple[float, float, float, float, float, float] = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5)
    """Anny shape: gender, age, muscle, weight, height, proportions, each in [0, 1]."""
    train_takes: int = 3
    """Number of train takes (at most 4)."""
    test_takes: int = 2
    """Number of test takes (at most 3)."""
    frames: int = 24
    """Frames per train take."""
    test_frames: int = 16
    """Frames per test take."""
    atlas_size: int = 512
    """Texture atlas side in pixels (X-Humans: 1024)."""
    rgbd: bool = False
    """Also render a colour + depth image per frame (800 × 1200 × image_scale, FoV 30°)."""
    image_scale: float = 1.0
    """Scale of the RGB-D image size relative to the official 800 × 1200."""
    depth_noise_mm: float = 0.0
    """Kinect-like noise on the written depth images (needs --rgbd; colour, mask and scans are
    unchanged): Gaussian noise of std depth_noise_mm · (z / z_ref)² on each pixel's depth z,
    where z_ref is the camera depth of the subject's centre (so this is the std at the subject),
    plus holes (depth 0) at grazing angles: a pixel whose surface normal makes an angle θ with
    its viewing ray is dropped with probability smoothstep((θ − 60°) / 20°) — 0 up to 60°,
    0.5 at 70°, 0.84 at 75°, 1 from 80°."""
    noise_mm: float = 0.0
    """Gaussian scan noise along the normal, standard deviation in mm."""
    holes: int = 0
    """Number of 4 cm holes punched into each scan (then scans are no longer watertight)."""
    skirt: bool = False
    """Add a loose skirt (a solid joined to the scan by a boolean union) that bridges the legs,
    so scans are no longer body vertices plus offsets; then no scan_to_body.npy is written."""
    pose_noise_deg: float = 0.0
    """Noisy registrations (seed Tab. 10): Gaussian rotation noise of this std (degrees per
    axis) on every body, finger and jaw joint of the written ANNY/ parameters and meshes (not
    the root orientation, eyes or translation); the scans are those of the true poses, byte for
    byte as without noise, and the true parameters go to true_params/ in each take."""
    expression_noise: float = 0.0
    """Std of Gaussian noise on each of the registration's 52 facial-action weights (scans
    unchanged; the true values in true_params/ as with --pose-noise-deg)."""
