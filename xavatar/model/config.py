"""Typed configuration of the avatar model (its training: :mod:`xavatar.train.config`; named
presets of whole methods: :mod:`xavatar.methods`)."""

from dataclasses import dataclass
from typing import Literal

#: What the geometry and texture fields are conditioned on: body pose and expression
#: (X-Avatar), or body pose only (SNARF, whose SMPL has no face).
Condition = Literal["pose_expression", "pose"]
#: What the geometry field is: an occupancy field (trained from scans, BCE on inside/outside)
#: or a signed distance field (trained from RGB-D point clouds: L1 on surface points + eikonal;
#: seed §2.6).
Geometry = Literal["occupancy", "sdf"]


@dataclass
class ModelConfig:
    geometry: Geometry = "occupancy"
    """"occupancy" (scan mode) or "sdf" (RGB-D mode, seed §2.6)."""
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
    """Texture MLP width (X-Avatar: 256)."""
    color_depth: int = 8
    """Texture MLP hidden layers (X-Avatar: 8)."""
    color_skip: int | None = 4
    """Texture MLP skip layer (None: no skip)."""
    condition: Condition = "pose_expression"
    """What the fields see: "pose_expression" (X-Avatar) or "pose" (body pose only, SNARF)."""
    skinning: Literal["mlp", "voxel"] = "mlp"
    """Skinning field: "mlp" (SNARF/X-Avatar network) or "voxel" (grids, Fast-SNARF spirit)."""
    skin_width: int = 128
    """Skinning MLP width (mlp field only)."""
    skin_depth: int = 5
    """Skinning MLP hidden layers (mlp field only)."""
    voxel_body_res: tuple[int, int, int] = (24, 48, 40)
    """Body grid resolution (D=z, H=y, W=x) of the voxel skinning field."""
    voxel_part_res: tuple[int, int, int] = (16, 16, 16)
    """Resolution of each hand / head grid of the voxel skinning field."""
    geometry_prior: Literal["none", "body", "displaced", "scans", "depth"] = "none"
    """"none" (X-Avatar: plain MLP, geometric init), "body" (MLP residual on the naked body's
    SDF) or "displaced" (residual on the SDF of the body plus per-vertex clothing offsets
    fitted to the train scans — SMPLX+D's surface — so that the clothed body, hair included,
    is there from step 0 and the network learns what offsets cannot: loose garments, pose-
    and expression-dependent change; scan mode only) or "scans" (residual on the median signed
    distance of a few train scans carried into the canonical pose along their nearest body
    vertices: geometry that is no offset of a body vertex, a skirt bridging the legs, is there
    from step 0 too; scan mode only) or "depth" (RGB-D mode's "scans": residual on a few
    train depth images' points carried into the canonical pose along their nearest body
    vertices and closed by Poisson reconstruction, joined with the naked body; RGB-D mode
    only)."""
    prior_expressions: bool = False
    """With the body prior: move the prior's surface near the face with the frame's
    expression through the body model's own blend shapes (normal component, first order;
    :class:`xavatar.model.prior.BodySDFPrior`), so expressions start right instead of being
    learned from ψ alone.  False: the zero-expression body (the residual learns them)."""
    support_distance: float | None = None
    """With the body prior: canonical points farther than this (m) from the body are empty
    (at most prior.TRUNCATION).  None: no limit."""
    residual_scale_hands: float = 1.0
    """With a geometry prior: the residual network's logit is multiplied by this on the hands
    (blended to 1 across the wrist; :func:`xavatar.model.prior.part_gains`).  1: a plain
    residual everywhere (X-Avatar has no prior).  The priors' hands and face are the body
    model's own, and the global residual network moves a 1 cm finger by the millimetres it
    moves everything else: on the default demo's subject the scans prior alone scores Hands /
    Face CD 0.73 / 0.45 mm, after 400 steps 1.03 / 0.54 (docs/model-and-training.md)."""
    residual_scale_face: float = 1.0
    """As ``residual_scale_hands``, on the face and the eyes / mouth (the prior's expressions
    are the body model's; the hair and the rest of the head keep the full residual)."""
    prior_body_res: tuple[int, int, int] = (48, 96, 64)
    """Body grid (D, H, W) of the precomputed body SDF (body prior only)."""
    prior_part_res: tuple[int, int, int] = (40, 40, 40)
    """Hand / head grids of the precomputed body SDF (body prior only)."""
    color_grid_channels: int = 0
    """Channels of a learned canonical feature grid that the texture MLP also reads
    (:mod:`xavatar.model.texture`; 0: none, X-Avatar's plain MLP)."""
    color_grid_res: tuple[int, int, int] = (48, 160, 128)
    """Body grid (D=z, H=y, W=x) of the texture feature grid (about 1 cm voxels)."""
    color_grid_head_res: tuple[int, int, int] = (64, 64, 64)
    """Head grid of the texture feature grid (about 5 mm voxels: eyes, mouth)."""
    broyden_steps: int = 50
    """Broyden iterations of the correspondence search (X-Avatar: 50)."""
    broyden_tolerance: float = 1e-5
    """Convergence threshold on the residual (m)."""
    broyden_divergence: float = 1.0
    """Residual (m) beyond which a candidate is dropped as diverged."""
    chunk: int = 200_000
    """Candidates per Broyden chunk (memory bound)."""
