"""X-Avatar (Shen, Guo et al., CVPR 2023): part-aware sampling and initialisation, body pose +
expression conditioning, full-rig skinning supervision (fingers, jaw, eyes).

Presets: ``paper`` reproduces the published sizes (for GPUs); ``quick`` is the same method sized
for a 2-core CPU (smaller fields, a voxel skinning field with a total-variation term, a
geometry prior — the median SDF of a few train scans carried into the canonical pose —
that follows the body model's expressions, a texture feature grid, fewer points and steps,
correspondence searches that start from the registration, a level loss that puts the surface
through scan points).  Each has an
RGB-D twin (:func:`rgbd_config`, seed §2.6).
"""

from dataclasses import replace

from xavatar.methods.base import MethodPreset, copy_config
from xavatar.methods.neural import NeuralMethod
from xavatar.model.config import ModelConfig
from xavatar.train.config import NeuralConfig, TrainConfig

PAPER = NeuralConfig(ModelConfig(), TrainConfig())

QUICK = NeuralConfig(
    ModelConfig(
        shape_width=128,
        shape_depth=5,
        shape_skip=3,
        cond_embed=8,
        color_width=64,
        color_depth=3,
        color_skip=None,
        color_grid_channels=4,
        skinning="voxel",
        voxel_part_res=(24, 24, 24),  # hands and head: 16³ is ~1.6 cm a voxel, wider than a finger
        # the SDF of a few train scans carried into the canonical pose: the skirt that no
        # body-vertex offset can reach is there from step 0 (ModelConfig.geometry_prior)
        geometry_prior="scans",
        prior_expressions=True,
        support_distance=0.2,
        # the prior's hands are the body model's: the residual at a tenth there (quick demo's
        # subject: Hands CD 1.12 → 0.86 mm, All 5.36 → 5.42; docs/model-and-training.md)
        residual_scale_hands=0.1,
        broyden_steps=30,
        chunk=60_000,
    ),
    TrainConfig(
        steps=400,
        frames_per_batch=2,
        points_per_frame=1500,
        uniform_fraction=0.25,
        uniform_pad=0.4,
        rgb_start=100,
        normal_points=100,
        color_points=1000,
        lambda_tv=0.1,
        # hand and head grids at a fifth of the rate: at the full rate they drift after
        # ~150 steps until the correspondence search fails there (TrainConfig)
        part_skinning_lr_scale=0.2,
        grad_clip=1.0,
        # geometry and skinning at 1e-3: at 2e-3 the skirt flaps after ~400 steps (quick
        # demo subject: All CD 5.4 mm at 135 steps, 12.4 at 400); the texture keeps 2e-3,
        # it starts late and has few steps (at 1e-3 too: PSNR 19.0 → 18.1 dB at 135 steps)
        lr=1e-3,
        texture_lr_scale=2.0,
        warmup_steps=30,
        init_steps=0,
        log_every=10,
        checkpoint_every=100,
        val_every=100,
        val_points=3000,
        pose_decay_steps=400,
        registration_starts=True,
        color_registration_starts=True,
        level_points=300,
    ),
)


def rgbd_config(base: NeuralConfig, lr: float, points_per_frame: int, frames_per_batch: int,
                eikonal_points: int, free_points: int = 0,
                color_points: int | None = None,
                rgb_start: int | None = None) -> NeuralConfig:  # fmt: skip
    """The RGB-D version of a scan config (seed §2.6, reference §4.5/4.7): an SDF instead of
    occupancy, min-pooling, L1 on the observed points' SDF + eikonal (λ 0.5), normal loss
    λ 0.1, no bone occupancy loss; on-surface samples only."""
    cfg = copy_config(base)
    # registration starts (issue 12), the texture feature grid, the expression prior and the
    # colour-sample count stay as they were in RGB-D mode until they are measured there; the
    # skinning total variation with the part grids' slower rate (issue 11) was measured on
    # the quick RGB-D demo's subject and bought nothing (All CD 8.85 → 8.81 mm), so it is off
    # the displaced and scans priors are fitted to scans, which RGB-D mode does not have:
    # the scans prior's RGB-D twin fuses the train depth images instead
    prior = {"displaced": "body", "scans": "depth"}.get(cfg.model.geometry_prior,
                                                         cfg.model.geometry_prior)  # fmt: skip
    # the per-part residual gains (issue 11) were measured in scan mode only: RGB-D keeps 1
    cfg.model = replace(cfg.model, geometry="sdf", color_grid_channels=0,
                        prior_expressions=False, geometry_prior=prior,
                        residual_scale_hands=1.0, residual_scale_face=1.0)  # fmt: skip
    cfg.train = replace(
        cfg.train, lr=lr, lambda_normal=0.1, lambda_bone=0.0, lambda_eikonal=0.5,
        points_per_frame=points_per_frame, frames_per_batch=frames_per_batch,
        eikonal_points=eikonal_points, free_points=free_points, registration_starts=False,
        color_registration_starts=False, level_points=0,  # its L1 on the SDF is the same idea
        lambda_tv=0.0, part_skinning_lr_scale=1.0,
        color_points=color_points or base.train.color_points,
        rgb_start=rgb_start or base.train.rgb_start,
    )  # fmt: skip
    return cfg


#: paper: X-Avatar's RGB-D settings (Adam 1e-4, 12,000 points of one frame per step, 6000
#: eikonal samples); quick: the quick preset's sizes and rate, plus free-space carving (our
#: addition, see TrainConfig.free_points).
RGBD_PAPER = rgbd_config(PAPER, lr=1e-4, points_per_frame=12_000, frames_per_batch=1,
                         eikonal_points=6000)  # fmt: skip
RGBD_QUICK = rgbd_config(QUICK, lr=QUICK.train.lr, points_per_frame=1000, frames_per_batch=2,
                         eikonal_points=1000, free_points=500, color_points=300,
                         rgb_start=150)  # fmt: skip

METHOD = NeuralMethod(
    "xavatar",
    "X-Avatar",
    "X-Avatar: part-aware sampling and initialisation, pose + expression condition, full rig",
    {
        "quick": MethodPreset(
            "the method sized for a 2-core CPU: small fields, voxel skinning, few points", QUICK
        ),
        "paper": MethodPreset("the published X-Avatar sizes (GPU)", PAPER),
    },
    {
        "quick": MethodPreset("RGB-D (SDF) at the quick sizes, for a 2-core CPU", RGBD_QUICK),
        "paper": MethodPreset("X-Avatar's published RGB-D settings (GPU)", RGBD_PAPER),
    },
)
