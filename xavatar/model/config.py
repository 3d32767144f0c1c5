"""Typed configuration of the avatar model and its training, with named presets.

``paper`` reproduces the published sizes (for GPUs); ``quick`` is the same method sized for a
2-core CPU (smaller fields, a voxel skinning field, fewer points and steps).
"""

from dataclasses import asdict, dataclass, field, replace


@dataclass
class ModelConfig:
    shape_width: int = 512
    """Geometry MLP width (X-Avatar: 512)."""
    shape_depth: int = 8
    """Geometry MLP hidden layers (X-Avatar: 8)."""
    shape_skip: int | None = 4
    """Hidden layer where the encoded point is re-injected."""
    cond_embed: int = 16
    """Size of the pose/expression embedding (lin_p0)."""
    frequencies: int = 4
    """Positional-encoding frequencies of geometry and texture fields."""
    color_width: int = 256
    color_depth: int = 8
    color_skip: int | None = 4
    skinning: str = "mlp"
    """Skinning field: "mlp" (SNARF/X-Avatar network) or "voxel" (grids, Fast-SNARF spirit)."""
    skin_width: int = 128
    skin_depth: int = 5
    voxel_body_res: tuple[int, int, int] = (24, 48, 40)
    """Body grid resolution (D=z, H=y, W=x) of the voxel skinning field."""
    voxel_part_res: tuple[int, int, int] = (16, 16, 16)
    """Resolution of each hand / head grid of the voxel skinning field."""
    geometry_prior: str = "none"
    """"none" (X-Avatar: plain MLP, geometric init) or "body" (MLP residual on the body's SDF)."""
    support_distance: float | None = None
    """With the body prior: canonical points farther than this (m) from the body are empty
    (at most prior.TRUNCATION).  None: no limit."""
    prior_body_res: tuple[int, int, int] = (48, 96, 64)
    prior_part_res: tuple[int, int, int] = (40, 40, 40)
    broyden_steps: int = 50
    broyden_tolerance: float = 1e-5
    broyden_divergence: float = 1.0
    chunk: int = 200_000
    """Candidates per Broyden chunk (memory bound)."""


@dataclass
class TrainConfig:
    steps: int = 45_000
    frames_per_batch: int = 4
    points_per_frame: int = 6000
    uniform_fraction: float = 200 / 5700
    """Share of uniform points in the bounding box (X-Avatar: 200 of 5700)."""
    uniform_pad: float = 0.1
    """Padding (m) of the scan's bounding box that the uniform points fill."""
    sigma: float = 0.01
    """Std of the Gaussian offsets of near-surface samples (m)."""
    lr: float = 1e-3
    grad_clip: float = 0.1
    warmup_steps: int = 0
    """Linear learning-rate warm-up (X-Avatar: none)."""
    rgb_start: int = 3_000
    """Step from which the RGB loss is on (X-Avatar: epoch 3)."""
    normal_points: int = 500
    """Face surface points per frame with a normal loss."""
    color_points: int = 1000
    """Surface points per frame with an RGB loss."""
    lambda_occ: float = 1.0
    lambda_normal: float = 1.0
    lambda_rgb: float = 1.0
    lambda_bone: float = 1.0
    lambda_joint: float = 10.0
    lambda_surface: float = 10.0
    lambda_tv: float = 0.0
    """Weight of the voxel skinning field's total-variation term (0: off; MLP fields have none)."""
    part_aware: bool = True
    """Part-aware sampling and initialisation (False: SNARF-style, all points use "full")."""
    init_steps: int = 2000
    """Pre-training steps of geometry + skinning on the body model (seed §2.2; cached)."""
    log_every: int = 10
    checkpoint_every: int = 1000
    val_every: int = 1000
    val_points: int = 4000
    seed: int = 0


@dataclass
class Preset:
    name: str
    description: str
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "Preset":
        model = dict(d["model"])
        for k in ("voxel_body_res", "voxel_part_res", "prior_body_res", "prior_part_res"):
            model[k] = tuple(model[k])
        return Preset(d["name"], d["description"], ModelConfig(**model), TrainConfig(**d["train"]))


PRESETS: dict[str, Preset] = {
    "paper": Preset("paper", "the published X-Avatar sizes (GPU)"),
    "quick": Preset(
        "quick",
        "the same method sized for a 2-core CPU: small fields, voxel skinning, few points",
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
        ),  # fmt: skip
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
        ),  # fmt: skip
    ),
}


def get_preset(name: str) -> Preset:
    from xavatar.errors import XAvatarError

    if name not in PRESETS:
        raise XAvatarError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    p = PRESETS[name]
    return replace(p, model=replace(p.model), train=replace(p.train))
