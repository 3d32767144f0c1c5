"""Joint positions → body-model pose by inverse kinematics.

Input npz: ``joints`` (T, J, 3) metres, ``names`` (J,) (SMPL-X / SMPL-H joint names, a BVH
family's names or Anny bone names), ``fps`` and ``up`` ("y", default, or "z").  Every named
joint with a slot (:mod:`xavatar.motion.skeletons`) is a target for its body-model joint; the
others are ignored and body-model joints without a target stay at rest.

The fit optimises, for all frames at once, the local rotations of the mapped bones that have a
mapped joint below them, and the root translation, on the model's rest skeleton (forward
kinematics of the joints only, no mesh): Adam on the squared joint error, plus a smoothness term
on the joints' accelerations and a small pull of the rotations towards rest (twist about a bone
is not seen in joint positions).  Stage 1 fits the root and the body joints, stage 2 adds the
fingers and refines everything.
"""

from pathlib import Path

import numpy as np
import torch

from xavatar.body.base import BodyModel, BodyParams
from xavatar.errors import DataError
from xavatar.motion.kinematics import (
    forward_kinematics,
    params_from_rotations,
    resample_linear,
    resample_times,
    rest_joints,
    to_matrix,
)
from xavatar.motion.skeletons import FINGER_SLOTS, TARGET_BONES, recognise

#: Weights of the fit (per joint, squared metres): smoothness of joint accelerations and the
#: pull of every rotation towards rest (per rad²).
SMOOTH_WEIGHT = 1.0
REST_WEIGHT = 1e-5


def _targets(names: list[str], body: BodyModel) -> tuple[list[int], list[int], list[bool], str]:
    family, slots = recognise(names, target=body.name)
    index = {n: i for i, n in enumerate(body.bone_names)}
    src, tgt, finger = [], [], []
    for i, slot in sorted(slots.items()):
        if family == body.name:
            bone = slot
        elif slot in TARGET_BONES[body.name]:
            bone = TARGET_BONES[body.name][slot][0]
        else:
            continue
        if bone in index:
            src.append(i)
            tgt.append(index[bone])
            finger.append(slot in FINGER_SLOTS or "finger" in slot)
    return src, tgt, finger, family


def fit_joint_positions(
    path: str | Path,
    data: dict,
    body: BodyModel,
    fps: float | None,
    iterations: int = 400,
) -> tuple[BodyParams, dict]:
    """Fit ``body`` to the joint positions of an npz's arrays ``data`` (see module docstring)."""
    path = Path(path)
    joints = np.asarray(data["joints"], np.float64) if "joints" in data else None
    if joints is None or joints.ndim != 3 or joints.shape[2] != 3:
        raise DataError(f"{path}: joints must have shape (T, J, 3)")
    if "names" not in data:
        raise DataError(f"{path}: joint positions need 'names' (J,) beside 'joints'")
    names = [str(n) for n in np.asarray(data["names"]).reshape(-1)]
    if len(names) != joints.shape[1]:
        raise DataError(f"{path}: {len(names)} names for {joints.shape[1]} joints")
    if joints.shape[0] == 0:
        raise DataError(f"{path}: the motion has no frames")
    if not np.isfinite(joints).all():
        raise DataError(f"{path}: joints contain NaN/inf")
    up = str(data.get("up", "y")).lower()
    if up not in ("y", "z"):
        raise DataError(f"{path}: up must be 'y' or 'z', got {up!r}")
    if up == "z":
        from xavatar.motion.npz import Z_UP_TO_Y_UP

        joints = joints @ Z_UP_TO_Y_UP.T
    src_fps = float(np.asarray(data.get("fps", 30.0)).reshape(-1)[0])
    if not np.isfinite(src_fps) or src_fps <= 0:
        raise DataError(f"{path}: fps must be a positive number")
    if fps is not None and abs(fps - src_fps) > 1e-6 and len(joints) > 1:
        joints = resample_linear(joints, resample_times(len(joints), src_fps, fps))
        src_fps = fps
    src, tgt, finger, family = _targets(names, body)
    params, info = fit_joints(torch.from_numpy(joints[:, src]).float(), tgt, finger, body,
                              iterations)  # fmt: skip
    info.update({
        "source": f"joint positions, {joints.shape[0]} frames, {len(names)} joints",
        "family": family, "fps": src_fps,
        "mapped": {names[s]: body.bone_names[t] for s, t in zip(src, tgt, strict=True)},
        "unmapped_source_joints": [n for i, n in enumerate(names) if i not in set(src)],
    })  # fmt: skip
    return params, info


def fit_joints(
    target: torch.Tensor,
    bones: list[int],
    finger: list[bool],
    body: BodyModel,
    iterations: int = 150,
    fk=forward_kinematics,
) -> tuple[BodyParams, dict]:
    """target (T, K, 3) positions of body-model joints ``bones`` (K,) → BodyParams and a
    report (mean error in mm for body and finger joints, jerk of input and output)."""
    t = target.shape[0]
    rest = rest_joints(body).float()
    parents = body.parents
    mapped = set(bones)
    has_target_below = set()
    for b in bones:
        p = parents[b]
        while p >= 0:
            has_target_below.add(p)
            p = parents[p]
    free = sorted(b for b in has_target_below if b in mapped or b == 0)
    # bones between mapped joints (twist, metacarpal) carry no rotation of their own
    free_index = torch.tensor(free)
    init = _initial_rotations(target.double(), bones, free, rest.double(), parents)
    aa = init.float().requires_grad_(True)
    hips = [k for k, b in enumerate(bones) if b == 0]
    start = target[:, hips[0]] - rest[0] if hips else target.mean(1) - rest[bones].mean(0)
    transl = start.clone().requires_grad_(True)
    tgt_idx = torch.tensor(bones)
    w = torch.where(torch.tensor(finger), 1.0, 1.0)
    eye = torch.eye(3).expand(t, body.num_bones, 3, 3)

    def joints_of(aa_, transl_):
        rot = eye.clone()
        rot[:, free_index] = to_matrix(aa_)
        _, pos = fk(rot, rest, parents, rest[0] + transl_)
        return pos[:, tgt_idx]

    def loss_fn(pos):
        data = ((pos - target) ** 2).sum(-1) * w
        loss = data.mean()
        if t > 2:
            acc = pos[2:] - 2 * pos[1:-1] + pos[:-2]
            loss = loss + SMOOTH_WEIGHT * (acc**2).sum(-1).mean()
        return loss + REST_WEIGHT * (aa**2).sum(-1).mean()

    opt = torch.optim.Adam([aa, transl], lr=0.01)
    for it in range(iterations):
        if it == iterations // 2:
            for g in opt.param_groups:
                g["lr"] = 0.003
        opt.zero_grad()
        pos = joints_of(aa, transl)
        loss = loss_fn(pos)
        loss.backward()
        opt.step()
    with torch.no_grad():
        pos = joints_of(aa, transl)
        err = (pos - target).norm(dim=-1) * 1000
        fmask = torch.tensor(finger)
        rot = torch.zeros(t, body.num_bones, 3)
        rot[:, free_index] = aa
        params = params_from_rotations(body, rot, transl)
    report = {
        "mean_joint_error_mm": {
            "body": round(float(err[:, ~fmask].mean()), 2) if (~fmask).any() else 0.0,
            "fingers": round(float(err[:, fmask].mean()), 2) if fmask.any() else 0.0,
        },
        "jerk_mm_per_frame3": {"input": round(_jerk(target), 3), "output": round(_jerk(pos), 3)},
        "joint_error_mm_per_joint": {
            body.bone_names[b]: round(float(err[:, k].mean()), 2) for k, b in enumerate(bones)
        },  # fmt: skip
        "target_bones_at_rest": [
            body.bone_names[b] for b in range(body.num_bones) if b not in free and b != 0
        ],  # fmt: skip
    }
    return params, report


def _initial_rotations(target, bones, free, rest, parents) -> torch.Tensor:
    """Top-down initial guess (T, len(free), 3): each free bone turns the rest offsets of its
    nearest targeted joints below it onto their targets (Kabsch; one joint: the smallest
    rotation), given its parent's rotation."""
    from xavatar.motion.kinematics import to_axis_angle

    t = target.shape[0]
    k_of = {b: k for k, b in enumerate(bones)}
    near: dict[int, list[int]] = {b: [] for b in free}
    for b in bones:
        p = parents[b]
        while p >= 0 and p not in near:
            p = parents[p]
        if p >= 0:
            near[p].append(b)
    glob = {}
    out = torch.zeros(t, len(free), 3, dtype=target.dtype)
    eye = torch.eye(3, dtype=target.dtype).expand(t, 3, 3)
    for n, b in enumerate(free):
        p = parents[b]
        while p >= 0 and p not in glob:
            p = parents[p]
        g_parent = glob.get(p, eye)
        kids = near[b]
        if b in k_of:
            here = target[:, k_of[b]]
        else:
            here = None
        if here is None or not kids:
            glob[b] = g_parent
            continue
        src = torch.stack([(g_parent @ (rest[c] - rest[b])) for c in kids], 1)  # (T, K, 3)
        dst = torch.stack([target[:, k_of[c]] - here for c in kids], 1)
        if len(kids) == 1:
            a = src[:, 0] / src[:, 0].norm(dim=-1, keepdim=True)
            d = dst[:, 0] / dst[:, 0].norm(dim=-1, keepdim=True).clamp_min(1e-9)
            v = torch.cross(a, d, dim=-1)
            c = (a * d).sum(-1).clamp(-1 + 1e-6, 1)
            vx = torch.zeros(t, 3, 3, dtype=target.dtype)
            vx[:, 0, 1], vx[:, 0, 2], vx[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
            vx = vx - vx.transpose(-1, -2)
            r = eye + vx + vx @ vx / (1 + c)[:, None, None]
        else:
            h = dst.transpose(-1, -2) @ src  # Σ d sᵀ
            u, _, vt = torch.linalg.svd(h)
            sign = torch.sign(torch.linalg.det(u @ vt))
            fix = torch.diag_embed(torch.stack([torch.ones_like(sign)] * 2 + [sign], -1))
            r = u @ fix @ vt
        glob[b] = r @ g_parent
        out[:, n] = to_axis_angle(g_parent.transpose(-1, -2) @ glob[b])
    return out


def _jerk(pos: torch.Tensor) -> float:
    """Mean magnitude of the third difference of joint positions (mm / frame³)."""
    if pos.shape[0] < 4:
        return 0.0
    j = pos[3:] - 3 * pos[2:-1] + 3 * pos[1:-2] - pos[:-3]
    return float(j.norm(dim=-1).mean() * 1000)
