"""Typed configuration of neural-avatar training.

:class:`NeuralConfig` is the whole config of a neural method (model + training); the named
presets of X-Avatar and SNARF built from it live in :mod:`xavatar.methods`.
"""

from dataclasses import dataclass, field
from typing import Annotated, Literal

import tyro

from xavatar.model.config import ModelConfig

#: Skinning supervision of the rig the avatar starts from (see :mod:`xavatar.train.rig`).
Rig = Literal["full", "body_only"]


@dataclass
class TrainConfig:
    """How a neural avatar is fitted (sampling, losses, optimiser, schedule)."""

    steps: int = 45_000
    """Optimiser steps of a run (``--max-steps`` overrides it)."""
    frames_per_batch: int = 4
    """Frames sampled per step."""
    points_per_frame: int = 6000
    """Occupancy samples per frame (split over parts as in X-Avatar's 5,700)."""
    uniform_fraction: float = 200 / 5700
    """Share of uniform points in the bounding box (X-Avatar: 200 of 5700)."""
    uniform_pad: float = 0.1
    """Padding (m) of the scan's bounding box that the uniform points fill."""
    sigma: float = 0.01
    """Std of the Gaussian offsets of near-surface samples (m)."""
    lr: float = 1e-3
    """Adam learning rate."""
    part_skinning_lr_scale: float = 1.0
    """Learning rate of a voxel skinning field's hand and head grids as a multiple of ``lr``
    (1: one rate for all, as X-Avatar; the body grid always has ``lr``).  The skinning field
    learns only through the implicit correction of the occupancy and level terms; at the
    full rate the fine part grids drift over a few hundred steps until forward skinning
    folds there (measured on the quick demo's subject, 135 → 400 steps: inside face / mouth
    points whose correspondence search fails 0.06 / 0.12 % → 1.0 / 2.1 %, Hands CD 1.1 →
    2.4 mm; at 0.2: 0.04 / 0.08 %, 1.25 mm), while the body grid needs its rate for loose
    clothing (docs/evaluation.md, "Why longer training hurt the hands")."""
    texture_lr_scale: float = 1.0
    """Learning rate of the texture field (colour network and colour feature grid) as a
    multiple of ``lr`` (1: one rate for all, as X-Avatar).  Lets the quick preset slow
    geometry and skinning down for long runs without slowing the colours, which start late
    and have few steps to learn (docs/evaluation.md, ablation rows lr1_135 / lr1_400)."""
    grad_clip: float = 0.1
    """Gradient-norm clipping (0: off)."""
    warmup_steps: int = 0
    """Linear learning-rate warm-up (X-Avatar: none)."""
    lr_final: float = 1.0
    """Learning-rate factor reached at the last step along a cosine from the end of the
    warm-up (1.0: constant, as X-Avatar)."""
    weight_average: float = 0.0
    """Decay of an exponential moving average of the networks' weights, updated after every
    step (0: off, as X-Avatar).  The checkpoint's ``model`` — what animation reads — is then
    the average; training goes on from the raw weights (``model_raw``).  The average's decay
    ramps up as min(decay, (1 + step) / (10 + step)) so that early weights fade.  The
    held-out validation during training (``val.csv``) reads the raw weights."""
    rgb_start: int = 3_000
    """Step from which the RGB loss is on (X-Avatar: epoch 3)."""
    normal_points: int = 500
    """Face surface points per frame with a normal loss (RGB-D mode: point-cloud points of
    any part)."""
    color_points: int = 1000
    """Surface points per frame with an RGB loss (RGB-D mode: of the sampled cloud points)."""
    color_sampling: Literal["parts", "uniform"] = "uniform"
    """Colour samples of part-aware training (scan mode, textured scans): "uniform" over the
    surface (what SNARF's non-part-aware sampling always uses) or "parts" (the official part
    shares: face and eyes/mouth 35 %, hands 26 %).  Measured on the quick demo's settings:
    uniform gives texture PSNR 17.5 dB against 15.2 with "parts" (the garments carry most of
    the image) at equal Face CD (1.91 vs 1.86 mm)."""
    lambda_occ: float = 1.0
    """Weight of the occupancy BCE loss."""
    lambda_normal: float = 1.0
    """Weight of the face normal loss."""
    level_points: int = 0
    """Scan mode: surface points per frame of the level loss, part-aware in the colour shares
    (hands on the registration, as their occupancy samples), 0: off (X-Avatar has no such
    term). The loss is L1 on the score there, in metres (|score| / SDF_SCALE: the prior's SDF
    up to the network's residual): the surface passes through them, as RGB-D mode's L1 on
    the SDF says; occupancy alone puts it where the near-surface labels balance."""
    lambda_level: float = 30.0
    """Weight of the level loss (see ``level_points``)."""
    lambda_rgb: float = 1.0
    """Weight of the RGB L1 loss (from rgb_start)."""
    lambda_bone: float = 1.0
    """Weight of the bone occupancy loss (points along bones are inside)."""
    lambda_joint: float = 10.0
    """Weight of the joint skinning loss (½ own bone, ½ parent at each joint)."""
    lambda_surface: float = 10.0
    """Weight of the surface skinning loss (body-model weights at face and hand vertices)."""
    lambda_tv: float = 0.0
    """Weight of the voxel skinning field's total-variation term (0: off; MLP fields have none)."""
    lambda_sdf: float = 1.0
    """Weight of the L1 loss on the SDF at observed point-cloud points (RGB-D mode)."""
    lambda_eikonal: float = 0.5
    """Weight of the eikonal loss (‖∇ sdf‖ − 1)² (RGB-D mode; seed §2.6: 0.5)."""
    eikonal_points: int = 6000
    """Canonical samples per frame of the eikonal loss: body-labelled canonical body vertices
    plus N(0, eikonal_sigma²) offsets (RGB-D mode; X-Avatar: 6000)."""
    eikonal_sigma: float = 0.05
    """Std (m) of the eikonal samples' offsets from the canonical body (X-Avatar: 0.05)."""
    free_points: int = 0
    """RGB-D mode: free-space samples per frame — points the depth image shows to be empty
    (in front of the observed surface along its rays, and on background rays beside the
    person) — whose SDF must not be negative (loss mean relu(−sdf), weight lambda_free).  Our
    addition, not X-Avatar's (0 in the paper preset): without it nothing removes geometry that
    wrong correspondences grow where no depth point lies (flaps off the legs and feet)."""
    lambda_free: float = 1.0
    """Weight of the free-space loss (with free_points > 0)."""
    cloud_max_distance: float = 0.15
    """RGB-D mode: point-cloud points farther than this (m) from the frame's registration are
    background (floor, walls, other people) and dropped."""
    part_aware: bool = True
    """Part-aware sampling and initialisation (False: SNARF-style, all points use "full")."""
    registration_starts: bool = False
    """Each training point's correspondence search starts from one candidate, the inverse
    skinning of its nearest registration vertex (the body model's weights there), and uses the
    init-bone set only where that does not converge (our speed design: ~1 candidate per point
    instead of 5–53).  False: every point searches from its init bones (X-Avatar, SNARF)."""
    color_registration_starts: bool = False
    """Colour samples only: their (gradient-free) correspondence search starts from the
    nearest registration vertex's inverse skinning, with the init-bone set only where that
    does not converge — even in a method whose occupancy samples search from all their init
    bones.  The colour loss trains the texture field alone on fixed correspondences, so this
    changes no geometry or skinning; it makes the colour samples' search cost one candidate
    per point instead of every bone's (SNARF's quick steps: 3.4 s with 1000 colour points
    per frame searched from all bones)."""
    rig: Rig = "full"
    """Skinning supervision: "full" (the body model's weights and joints, fingers and face
    included: X-Avatar) or "body_only" (hands and face rigid, no finger/jaw/eye joint targets:
    SNARF on SMPL); see :mod:`xavatar.train.rig`."""
    skinning_diffusion: int = 0
    """Jacobi steps that diffuse the voxel skinning field's starting weights into the space
    away from the body (:func:`xavatar.train.init.diffuse_weights`): loose clothing starts
    with a smooth blend of the bones around it.  0: the nearest body vertices' weights
    everywhere (X-Avatar's pre-training)."""
    prior_fit_every: int = 4
    """With the ``displaced`` geometry prior: every n-th train frame fits its clothing offsets
    (the SMPLX+D fit, before the first step; ~1 s a frame)."""
    prior_scan_frames: int = 12
    """With the ``scans`` geometry prior: train scans (evenly spread over the split) carried
    into the canonical pose and median-combined (~1 s a frame).  12 rather than 6: each scan
    is carried along its frame's registration, so the median also averages registration
    error out — on our own registrations of the quick demo's subject (issue 13,
    bench_register_train) 6 → 12 moved the avatar 6.27 / 0.92 / 0.62 → 6.15 / 0.92 / 0.60 mm
    All / Hands / Face CD, on the true ones 5.40 / 0.85 / 0.52 → 5.46 / 0.85 / 0.55."""
    prior_depth_frames: int = 12
    """With the ``depth`` geometry prior (RGB-D): train depth images (evenly spread over the
    split) fused in the canonical pose; each shows one side of the person, so more than the
    scans prior's scans."""
    prior_carry: Literal["nearest", "search"] = "nearest"
    """How the ``scans`` prior carries a scan vertex into the canonical pose: along its nearest
    posed body vertex ("nearest"), or from there onto the root of the initialised deformer's
    correspondence search ("search": consistent with a diffused skinning start)."""
    prior_max_spread: float = 0.01
    """Displaced prior: a vertex whose offsets vary across the frames by more than this (RMS,
    m) keeps less of its mean offset, none from twice this — the garments that move with the
    body (shirt, trousers, hair) enter the prior, loose ones (a skirt, whose closest point to a
    thigh changes with every pose) are left to the network, on the naked body."""
    prior_smoothing: int = 5
    """Displaced prior: Laplacian smoothing steps of the offsets over the body mesh (after the
    spread gate), so that the prior's surface is as smooth as the body's."""
    init_steps: int = 2000
    """Pre-training steps of geometry + skinning on the body model (seed §2.2; cached)."""
    log_every: int = 10
    """Steps between log.csv rows."""
    tensorboard: bool = True
    """Also write TensorBoard scalars (RUN/tensorboard/) when the package is installed."""
    checkpoint_every: int = 1000
    """Checkpoint every this many steps ..."""
    checkpoint_minutes: float = 5.0
    """... and at least this often (wall-clock minutes), so a killed run loses little."""
    deterministic: bool = False
    """One torch thread and deterministic algorithms: two runs with the same seed give bitwise
    equal weights (slower; without it, multi-threaded reductions differ in the last bits)."""
    val_every: int = 1000
    """Steps between held-out occupancy accuracy measurements (val.csv)."""
    val_points: int = 4000
    """Near-surface points per held-out frame in that measurement."""
    optimize_poses: Annotated[bool, tyro.conf.arg(aliases=("--optimize-poses",))] = False
    """Jointly optimise per-frame offsets of the train frames' body, hand and jaw poses and
    expressions from the registration (seed §5.6, for noisy registrations); the hand samples
    then come from the scan instead of the registration, and the refined parameters are
    written to RUN/refined_params/<split>/<Take>/ in the subject's parameter format."""
    pose_lr: float = 3e-3
    """Adam learning rate of the pose offsets (with optimize_poses)."""
    pose_decay_steps: int = 45_000
    """Steps over which the pose learning rate decays along a cosine to 1 % of pose_lr, then
    stays there (0: constant).  A constant rate leaves the poses jittering at its noise floor.
    A step count of its own, not train.steps, so that a resumed run continues exactly."""
    lambda_pose_prior: float = 1.0
    """Weight of the prior that keeps the offsets near the registration: per frame the sum of
    squared offsets (radians for rotations, weights for expressions), averaged over frames."""


@dataclass
class NeuralConfig:
    """Everything a neural method (X-Avatar, SNARF) is fitted with."""

    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    @staticmethod
    def from_dict(d: dict) -> "NeuralConfig":
        """Inverse of ``dataclasses.asdict`` (JSON turns tuples into lists)."""
        model = dict(d["model"])
        for k in ("voxel_body_res", "voxel_part_res", "prior_body_res", "prior_part_res",
                  "color_grid_res", "color_grid_head_res"):  # fmt: skip
            if k in model:  # runs written before a field existed get its default
                model[k] = tuple(model[k])
        return NeuralConfig(ModelConfig(**model), TrainConfig(**d["train"]))
