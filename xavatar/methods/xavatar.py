"""X-Avatar (Shen, Guo et al., CVPR 2023): part-aware sampling and initialisation, body pose +
expression conditioning, full-rig skinning supervision (fingers, jaw, eyes).

Presets: ``paper`` reproduces the published sizes (for GPUs); ``quick`` is the same method sized
for a 2-core CPU (smaller fields, a voxel skinning field, a body-SDF geometry prior, fewer
points and steps).
"""

from xavatar.methods.base import MethodPreset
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
        skinning="voxel",
        geometry_prior="body",
        support_distance=0.2,
        broyden_steps=30,
        chunk=60_000,
    ),
    TrainConfig(
        steps=400,
        frames_per_batch=2,
        points_per_frame=1500,
        uniform_fraction=0.25,
        uniform_pad=0.4,
        rgb_start=150,
        normal_points=100,
        color_points=300,
        grad_clip=1.0,
        lr=2e-3,
        warmup_steps=30,
        init_steps=0,
        log_every=10,
        checkpoint_every=100,
        val_every=100,
        val_points=3000,
        pose_decay_steps=400,
    ),
)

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
)
