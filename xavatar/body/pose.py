"""Absolute per-bone rotations ↔ :class:`BodyParams`, and the rest skeleton.

"Absolute" local rotations are the rotations of every bone relative to the model's *rest
skeleton* (all of them zero: straight limbs, flat hands — SMPL-X's hand mean added back), in the
axes of the rest pose's world frame.  Motion import, export and the keypoint fitting all pose the
body through these.
"""


from functools import lru_cache

import torch
from torch import Tensor

from xavatar.body.base import BodyModel, BodyParams


def body_rotations(body: BodyModel, params: BodyParams) -> Tensor:
    """Per-bone *absolute* local axis-angle (B, J, 3) of ``params`` (SMPL-X hand poses have
    the hand mean added back, so zero is the flat hand of the model's rest skeleton)."""
    if body.name == "anny":
        return body.local_rotations(params)
    b = params.batch_size
    mean = body.hands_mean.to(params.left_hand_pose)
    return torch.cat([
        params.global_orient.view(b, 1, 3), params.body_pose.view(b, -1, 3),
        params.jaw_pose.view(b, 1, 3), params.eye_pose.view(b, 2, 3),
        (params.left_hand_pose + mean[:45]).view(b, -1, 3),
        (params.right_hand_pose + mean[45:]).view(b, -1, 3),
    ], dim=1)  # fmt: skip


def params_from_rotations(
    body: BodyModel, rotations: Tensor, transl: Tensor, expression: Tensor | None = None
) -> BodyParams:
    """Inverse of :func:`body_rotations`: per-bone absolute axis-angle (B, J, 3) and
    translation (B, 3) → BodyParams (zero expression unless given)."""
    b = rotations.shape[0]
    p = body.zero_params(b)
    rotations = rotations.to(p.body_pose)
    for field, bones in bone_fields(body).items():
        setattr(p, field, rotations[:, bones].reshape(b, -1).clone())
    if body.name != "anny":  # SMPL-X hand poses are relative to the hand mean
        mean = body.hands_mean.to(p.body_pose)
        p.left_hand_pose = p.left_hand_pose - mean[:45]
        p.right_hand_pose = p.right_hand_pose - mean[45:]
    p.transl = transl.to(p.body_pose).clone()
    if expression is not None:
        p.expression = expression.to(p.body_pose).clone()
    return p


def rest_joints(body: BodyModel) -> Tensor:
    """(J, 3) joints of the model's rest skeleton: every absolute rotation zero, no
    translation, the subject's shape."""
    zeros = torch.zeros(1, body.num_bones, 3)
    params = params_from_rotations(body, zeros, torch.zeros(1, 3))
    with torch.no_grad():
        return body(params, validate=False).joints[0].double()


@lru_cache(maxsize=16)
def _levels(parents: tuple[int, ...]) -> list[tuple[Tensor, Tensor]]:
    """Joints grouped by depth below the root: [(joint indices, their parents)] per level."""
    depth = []
    for j, p in enumerate(parents):
        if p >= j:
            raise ValueError("parents must come before their children")
        depth.append(0 if p < 0 else depth[p] + 1)
    out = []
    for d in range(1, max(depth) + 1):
        idx = [j for j in range(len(parents)) if depth[j] == d]
        out.append((torch.tensor(idx), torch.tensor([parents[j] for j in idx])))
    return out


def forward_kinematics(
    rotations: Tensor, rest: Tensor, parents: list[int], root: Tensor
) -> tuple[Tensor, Tensor]:
    """Local rotations (T, J, 3, 3), rest joints (J, 3) or (T, J, 3), root positions (T, 3) → global
    rotations (T, J, 3, 3) and joint positions (T, J, 3).  One batched step per tree level
    (differentiable); :func:`forward_kinematics_reference` is the per-joint loop."""
    roots = [j for j, p in enumerate(parents) if p < 0]
    if roots != [0]:
        raise ValueError("forward_kinematics needs joint 0 as the only root")
    glob = rotations.clone()
    pos = rest.to(root).expand(rotations.shape[0], -1, -1).clone()
    pos[:, 0] = root
    for idx, par in _levels(tuple(parents)):
        g_par = glob[:, par]
        offset = (rest[..., idx, :] - rest[..., par, :]).to(root)
        pos[:, idx] = pos[:, par] + (g_par @ offset.unsqueeze(-1)).squeeze(-1)
        glob[:, idx] = g_par @ rotations[:, idx]
    return glob, pos


def bone_fields(body: BodyModel) -> dict[str, list[int]]:
    """Which bones each rotation field of :class:`BodyParams` holds: {field: bone indices}."""
    if body.name == "anny":
        return {
            "global_orient": [0],
            "body_pose": list(body.body_bones),
            "left_hand_pose": list(body.left_hand_bones),
            "right_hand_pose": list(body.right_hand_bones),
            "jaw_pose": [body.jaw_bone],
            "eye_pose": list(body.eye_bones),
        }
    return {
        "global_orient": [0],
        "body_pose": list(range(1, 22)),
        "jaw_pose": [22],
        "eye_pose": [23, 24],
        "left_hand_pose": list(range(25, 40)),
        "right_hand_pose": list(range(40, 55)),
    }
