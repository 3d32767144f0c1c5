"""Noisy registrations for ``xavatar synth --pose-noise-deg / --expression-noise`` (the set-up of
seed §5.6, Tab. 10): the scans stay those of the true poses; only the written registration
(``ANNY/`` parameters and mesh) is perturbed, and the true parameters go to ``true_params/``."""

import math

import numpy as np
import torch

from xavatar.body.base import BodyModel, BodyParams
from xavatar.body.lbs import axis_angle_to_matrix, matrix_to_axis_angle

#: Perturbed rotation fields: every body, finger and jaw joint (not the root orientation or the
#: eyes; the translation is left alone too, as in the paper).
NOISY_ROTATIONS = ("body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose")


def perturb_registration(
    params: BodyParams,
    body: BodyModel,
    pose_noise_deg: float,
    expression_noise: float,
    rng: np.random.Generator,
) -> BodyParams:
    """A copy of ``params`` (B frames) with Gaussian rotation noise on each joint of
    :data:`NOISY_ROTATIONS` — R_noisy = exp([δ]ₓ) R with δ ~ N(0, σ² I₃), σ = ``pose_noise_deg``
    in radians, so the rotation between true and noisy joint has per-axis std σ — and
    N(0, ``expression_noise``²) on each expression value (clamped to the body's accepted
    range).  ``rng`` is used only here (the scans draw from their own generator)."""
    out = params.to()  # a new BodyParams; its fields are replaced below, never written into
    sigma = math.radians(pose_noise_deg)
    for key in NOISY_ROTATIONS:
        value = getattr(out, key)
        joints = value.reshape(value.shape[0], -1, 3)
        delta = torch.from_numpy(rng.normal(0.0, sigma, joints.shape)).to(value.dtype)
        noisy = matrix_to_axis_angle(axis_angle_to_matrix(delta) @ axis_angle_to_matrix(joints))
        setattr(out, key, noisy.reshape(value.shape).contiguous())
    noise = rng.normal(0.0, expression_noise, tuple(out.expression.shape))
    low, high = body.expression_range
    out.expression = (out.expression + torch.from_numpy(noise).to(out.expression.dtype)).clamp(
        low, high
    )
    return out
