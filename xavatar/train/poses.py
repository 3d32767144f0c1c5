"""Joint optimisation of the train frames' poses (``TrainConfig.optimize_poses``, seed §5.6).

Registrations are estimates: with noisy ones the avatar learns from scans posed differently
from what their parameters say.  :class:`PoseOffsets` holds, per train frame, learnable
offsets δ added to the registration's body, hand and jaw poses (axis-angle, radians) and
expression: θ = θ_reg + δ.  The bone transforms and the fields' condition of a frame are
recomputed from θ by the body model every step, so occupancy, normal and colour losses reach
δ through the deformer (implicit differentiation: dx_c/dB = −J⁻¹ ∂x_d/∂B) and through the
condition.  A quadratic prior keeps δ near zero; root orientation, translation and eyes are not
optimised (the paper's noise leaves root and translation alone).

The refined parameters land in ``RUN/refined_params/<split>/<Take>/<ANNY|SMPLX>/`` — the
registration files with the optimised fields replaced, a take folder that ``xavatar animate
--motion`` reads as it is (:func:`refined_take`).
"""

import os
from pathlib import Path

import torch
from torch import Tensor, nn

from xavatar.body import lbs
from xavatar.body.base import BodyModel, BodyParams
from xavatar.data.params import ANNY_FIELDS
from xavatar.data.xhumans import SMPLX_KEYS, Subject, read_params_pkl, write_params_pkl
from xavatar.errors import DataError

#: The optimised fields of :class:`BodyParams` (θ_b, both hands, jaw, ψ).
POSE_FIELDS = ("body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "expression")
#: Rotation fields among them (axis-angle, 3 values per joint).
ROTATION_FIELDS = POSE_FIELDS[:4]
#: Folder of the refined parameters in a run folder.
REFINED_DIR = "refined_params"


class PoseOffsets(nn.Module):
    """Per-frame learnable offsets from the registrations of F frames.

    base: the frames' registrations (F frames, translation-free as the training frames are);
    its fields are kept as non-persistent buffers, so the state dict (what checkpoints store)
    holds the offsets only: ``offsets.<field>`` (F, size), zero at the start.
    """

    def __init__(self, base: BodyParams) -> None:
        super().__init__()
        for name, value in base.as_dict().items():
            if value is not None:
                self.register_buffer(f"base_{name}", value.detach().clone(), persistent=False)
        self.has_shape = base.shape is not None
        self.offsets = nn.ParameterDict(
            {k: nn.Parameter(torch.zeros_like(getattr(base, k))) for k in POSE_FIELDS}
        )

    @property
    def num_frames(self) -> int:
        return self.base_global_orient.shape[0]

    def params(self, index: Tensor | None = None) -> BodyParams:
        """Refined parameters θ_reg + δ of frames ``index`` (K,) (default: all), differentiable
        with respect to the offsets."""
        sel = slice(None) if index is None else index
        fields = {}
        for name in ("global_orient", "transl", "body_pose", "left_hand_pose", "right_hand_pose",
                     "jaw_pose", "eye_pose", "expression"):  # fmt: skip
            value = getattr(self, f"base_{name}")[sel]
            if name in self.offsets:
                value = value + self.offsets[name][sel]
            fields[name] = value
        shape = self.base_shape[sel] if self.has_shape else None
        return BodyParams(**fields, shape=shape)

    def inputs(self, body: BodyModel, index: Tensor) -> tuple[Tensor, Tensor]:
        """Condition (K, C) and canonical → posed bone transforms (K, J, 4, 4) of frames
        ``index`` (K,) from their refined parameters (what :class:`~xavatar.train.data.Frame`
        holds for the registration)."""
        p = self.params(index)
        return body.condition(p), body(p, validate=False).bone_transforms

    def prior(self) -> Tensor:
        """Σ over a frame's offset values of δ², averaged over all frames (a scalar)."""
        total = sum(v.pow(2).sum(-1) for v in self.offsets.values())
        return total.mean()

    @torch.no_grad()
    def offset_angles(self) -> Tensor:
        """(F, K) angle (rad) of the rotation between each optimised joint's refined and
        registered rotation (K: body, hand and jaw joints)."""
        f = self.num_frames
        refined = self.params(None)
        new = torch.cat([getattr(refined, k).view(f, -1, 3) for k in ROTATION_FIELDS], 1)
        old = torch.cat([getattr(self, f"base_{k}").view(f, -1, 3) for k in ROTATION_FIELDS], 1)
        return rotation_angle(new, old)


def rotation_angle(a: Tensor, b: Tensor) -> Tensor:
    """Angle (rad) of the rotation between axis-angles a and b (…, 3) → (…) (in float64)."""
    rel = lbs.axis_angle_to_matrix(a.double()) @ lbs.axis_angle_to_matrix(b.double()).mT
    return lbs.matrix_to_axis_angle(rel).norm(dim=-1).to(a.dtype)


def write_refined_params(
    out: Path, subject: Subject, split: str, frames: list[tuple[str, int]], refined: BodyParams
) -> Path:
    """Write the refined parameters of ``frames`` ((take name, frame id) in row order of
    ``refined``) as ``out/refined_params/<split>/<Take>/<ANNY|SMPLX>/<the registration's file
    name>``: each file is the frame's registration with the optimised fields replaced (the
    root translation is the registration's own).  Files are replaced atomically."""
    takes = {t.name: t for t in subject.all_takes(split)}
    root = Path(out) / REFINED_DIR / split
    values = {k: getattr(refined, k).detach().cpu().numpy() for k in POSE_FIELDS}
    anny = {k: int(getattr(refined, k).shape[-1]) for k in ANNY_FIELDS}
    for row, (take_name, frame) in enumerate(frames):
        take = takes[take_name]
        source = take.params_file(frame)
        sizes = SMPLX_KEYS if take.params_dir == "SMPLX" else anny
        fields = read_params_pkl(source, sizes)
        for k in POSE_FIELDS:
            fields[k] = values[k][row]
        target = root / take_name / take.params_dir / source.name
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.partial")
        write_params_pkl(tmp, fields)
        os.replace(tmp, target)
    return root


def refined_take(run: str | Path, take: str, split: str = "train") -> Path:
    """The take folder of a run's refined parameters for ``take`` (an ``animate --motion``)."""
    path = Path(run) / REFINED_DIR / split / take
    if not path.is_dir():
        raise DataError(
            f"{path} does not exist: the run was not trained with --train.optimize-poses, or "
            f"{take} is not one of its {split} takes"
        )
    return path


@torch.no_grad()
def pose_errors(body: BodyModel, estimate: BodyParams, truth: BodyParams) -> dict[str, float]:
    """How far ``estimate`` is from ``truth`` (same frames): mean joint-rotation error (deg)
    over the optimised joints (body, fingers, jaw) and over the finger joints, and mean joint
    position error (mm) over all joints and over the hand bones' joints (global translation
    and root orientation included as given)."""

    def rotations(p: BodyParams, keys) -> Tensor:
        return torch.cat([getattr(p, k).view(p.batch_size, -1, 3) for k in keys], 1)

    angle = rotation_angle(rotations(estimate, ROTATION_FIELDS), rotations(truth, ROTATION_FIELDS))
    hands = ("left_hand_pose", "right_hand_pose")
    hand_angle = rotation_angle(rotations(estimate, hands), rotations(truth, hands))
    je = body(estimate, validate=False).joints
    jt = body(truth, validate=False).joints
    dist = (je - jt).norm(dim=-1) * 1000
    hand_bones = torch.cat([body.bone_groups["left_hand"], body.bone_groups["right_hand"]])
    return {
        "joint_angle_deg": float(angle.mean().rad2deg()),
        "hand_joint_angle_deg": float(hand_angle.mean().rad2deg()),
        "joint_position_mm": float(dist.mean()),
        "hand_joint_position_mm": float(dist[:, hand_bones.cpu()].mean()),
    }
