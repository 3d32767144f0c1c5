"""Joint positions → body-model pose by inverse kinematics with the keypoint-fitting stages.

Input npz: ``joints`` (T, J, 3) metres, ``names`` (J,) (SMPL-X / SMPL-H joint names, a BVH
family's names or Anny bone names), ``fps`` and ``up`` ("y", default, or "z").  Every named
joint with a slot (:mod:`xavatar.motion.skeletons`) is a target for its body-model joint; the
others are ignored and body-model joints without a target stay at rest.

The fit is the registration's: :class:`xavatar.fitting.fit.Fitter` with the body's joints as
landmarks (:meth:`~xavatar.fitting.landmarks.LandmarkRegressor.of_joints`) on a
:class:`~xavatar.fitting.poser.Poser` without expressions, run over windows of consecutive
frames fitted together (the batch is the window; windows overlap and are cross-faded) with
the stages of :data:`IK_STAGES`: squared joint error (GMoF with a wide σ, ≈ L2), a temporal
term over the window (third differences of the joints and of the bones' frame-to-frame
rotations), and the pose priors (twist about a bone is invisible in joint positions).  Only
the root and the mapped bones with a mapped joint below them turn; the others (twist bones,
metacarpals, leaves, bones of absent joints) stay at rest.  The start is analytic: the targets
smoothed over time as the temporal term would (:func:`smooth_sequence`), then top-down each
bone turns its rest offsets onto them (Kabsch).
"""

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from xavatar.body.base import BodyModel, BodyParams
from xavatar.errors import DataError
from xavatar.fitting.fit import FitState, Fitter, Stage
from xavatar.fitting.landmarks import LandmarkRegressor
from xavatar.fitting.poser import Poser
from xavatar.motion.kinematics import (
    params_from_rotations,
    resample_linear,
    resample_times,
    to_axis_angle,
    to_matrix,
)
from xavatar.motion.skeletons import FINGER_SLOTS, TARGET_BONES, recognise

_POSE = ("global", "transl", "body")
_HANDS = ("left_hand", "right_hand")
#: The IK stages: body joints first, then all joints with the fingers.  Weights multiply cm²
#: of joint error and of the joints' and bone ends' jerk (third difference over frames, at
#: 30 fps; a second-difference penalty pulls the first and last frames of a curved path
#: towards a straight line: 35 mm at a fast spin, against 5 mm), and rad² for the priors.
IK_STAGES = (
    Stage("body", _POSE, 2, landmarks={"body": 1.0}, sigma_cm=20.0, pose_prior=1e-4,
          temporal=0.35, temporal_rotation=0.3, temporal_order=3),
    Stage("all", _POSE + _HANDS, 10, landmarks={"body": 1.0, "fingers": 1.0}, sigma_cm=20.0,
          pose_prior=1e-4, hand_prior=1e-4, temporal=0.35, temporal_rotation=0.3,
          temporal_order=3),
)  # fmt: skip
#: Frames fitted together (one batch), and how many consecutive windows share (cross-faded).
WINDOW, OVERLAP = 128, 16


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
                              fps=src_fps)  # fmt: skip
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
    stages: tuple[Stage, ...] = IK_STAGES,
    window: int = WINDOW,
    overlap: int = OVERLAP,
    fps: float = 30.0,
) -> tuple[BodyParams, dict]:
    """target (T, K, 3) positions of body-model joints ``bones`` (K,), ``finger`` (K,) which
    are finger joints → BodyParams (T frames) and a report: mean error in mm of body and finger
    joints and per joint, jerk of input and output, bones left at rest, per-stage energies.

    The stages' temporal weights are meant for 30 fps and scaled by (fps / 30)^(2k) (k the
    order of the differences), which keeps the smoothing's cut-off frequency in Hz."""
    t = target.shape[0]
    rate = [(fps / 30.0) ** (2 * s.temporal_order) for s in stages]
    stages = tuple(replace(s, temporal=s.temporal * r, temporal_rotation=s.temporal_rotation * r)
                   for s, r in zip(stages, rate, strict=True))  # fmt: skip
    target = target.float()
    parents = body.parents
    has_target_below = set()
    for b in bones:
        p = parents[b]
        while p >= 0:
            has_target_below.add(p)
            p = parents[p]
    free = sorted(b for b in has_target_below if b in set(bones) or b == 0)
    # bones between mapped joints (twist, metacarpal) carry no rotation of their own
    rotating = torch.zeros(body.num_bones, dtype=torch.bool)
    rotating[free] = True
    poser = Poser(body, expressions=False)
    names = [body.bone_names[b] for b in bones]
    regressor = LandmarkRegressor.of_joints(names, bones, poser.num_vertices)
    fmask = torch.tensor(finger, dtype=torch.bool)
    groups = {"body": np.flatnonzero(~fmask.numpy()), "fingers": np.flatnonzero(fmask.numpy())}
    fitter = Fitter(body, poser, regressor, groups, rotating=rotating)

    rest = poser.rest_joints.double()
    start = fitter.initial_state(t)
    # start from the targets smoothed as the stages' temporal term would (without the
    # skeleton): the stages then only reconcile them with fixed bone lengths, instead of
    # diffusing the smoothing through a whole window step by step
    share = torch.where(fmask, fmask.sum(), (~fmask).sum()).double() / len(bones)
    last = stages[-1] if stages else Stage("none", (), 0)
    smooth = smooth_sequence(target.double(), last.temporal * share, last.temporal_order)
    start.rotations[:, free] = _initial_rotations(smooth, bones, free, rest, parents).float()
    hips = [k for k, b in enumerate(bones) if b == 0]
    smooth = smooth.float()
    root = smooth[:, hips[0]] if hips else smooth.mean(1) - (rest[bones] - rest[0]).mean(0).float()
    start.transl = root - poser.rest_joints[0]
    confidence = torch.ones(target.shape[:2])

    rotations, transl = start.rotations.clone(), start.transl.clone()
    log: list[dict] = []
    clock = time.perf_counter()
    for a, b, ramp in _windows(t, window, overlap):
        part = FitState(start.rotations[a:b], start.transl[a:b], start.expression[a:b],
                        start.shape_offset)  # fmt: skip
        part, entries = fitter.run(part, list(stages), target[a:b], confidence[a:b])
        # cross-fade from the previous window's result: R = R_prev · exp(w · log(R_prevᵀ R))
        prev = to_matrix(rotations[a:b])
        delta = to_axis_angle(prev.transpose(-1, -2) @ to_matrix(part.rotations))
        rotations[a:b] = to_axis_angle(prev @ to_matrix(ramp[:, None, None] * delta))
        transl[a:b] += ramp[:, None] * (part.transl - transl[a:b])
        log += [{**e, "frames": [a, b]} for e in entries]
    with torch.no_grad():
        _, pos = poser(rotations, transl)
        pos = pos[:, bones]
        err = (pos - target).norm(dim=-1) * 1000
    params = params_from_rotations(body, rotations, transl)
    report = {
        "mean_joint_error_mm": {
            "body": round(float(err[:, ~fmask].mean()), 2) if (~fmask).any() else 0.0,
            "fingers": round(float(err[:, fmask].mean()), 2) if fmask.any() else 0.0,
        },
        "jerk_mm_per_frame3": {"input": round(jerk(target), 3), "output": round(jerk(pos), 3)},
        "joint_error_mm_per_joint": {
            body.bone_names[b]: round(float(err[:, k].mean()), 2) for k, b in enumerate(bones)
        },  # fmt: skip
        "target_bones_at_rest": [
            body.bone_names[b] for b in range(body.num_bones) if b not in free and b != 0
        ],  # fmt: skip
        "fit": {
            "window": window,
            "overlap": overlap,
            "seconds": round(time.perf_counter() - clock, 3),
            "stages": [s.name for s in stages],
            "energy": [[e["energy_start"], e["energy_end"]] for e in log],
        },
    }
    return params, report


def smooth_sequence(x: torch.Tensor, weight: torch.Tensor | float, order: int = 2) -> torch.Tensor:
    """argmin_y Σ_t ‖y_t − x_t‖² + w Σ ‖Δᵏ y‖² of a sequence x (T, K, 3), per point with weight
    w (K,) or one w, Δᵏ the difference of order k = ``order`` over frames: a banded linear
    solve (I + w DᵀD) y = x."""
    from math import comb

    from scipy.linalg import solveh_banded

    t, k = x.shape[:2]
    w = torch.as_tensor(weight, dtype=torch.float64).expand(k).numpy()
    if t <= order:
        return x.clone()
    # DᵀD of the difference operator D ((T − k) rows of binomial coefficients): banded
    c = np.array([(-1.0) ** (order - i) * comb(order, i) for i in range(order + 1)])
    band = np.zeros((order + 1, t))  # solveh_banded's upper form: row order − m = diagonal m
    for p in range(order + 1):
        for q in range(p, order + 1):
            band[order - (q - p), q : q + t - order] += c[p] * c[q]
    out = x.double().numpy().copy()
    for value in np.unique(w):
        if value == 0:
            continue
        ab = value * band
        ab[order] += 1.0
        cols = np.flatnonzero(w == value)
        rhs = out[:, cols].reshape(t, -1)
        out[:, cols] = solveh_banded(ab, rhs).reshape(t, len(cols), 3)
    return torch.from_numpy(out).to(x)


def _windows(t: int, size: int, overlap: int) -> list[tuple[int, int, torch.Tensor]]:
    """Windows (start, stop, ramp (stop − start,)) covering T frames; consecutive windows share
    at least ``overlap`` frames, over which ``ramp`` rises from 0 to 1 (1 elsewhere)."""
    if t <= size:
        return [(0, t, torch.ones(t))]
    step = size - overlap
    starts = list(range(0, t - size, step)) + [t - size]
    out = []
    for n, a in enumerate(starts):
        ramp = torch.ones(size)
        if n > 0:
            shared = starts[n - 1] + size - a
            ramp[:shared] = torch.arange(1, shared + 1) / (shared + 1)
        out.append((a, a + size, ramp))
    return out


def _initial_rotations(target, bones, free, rest, parents) -> torch.Tensor:
    """Top-down initial guess (T, len(free), 3): each free bone turns the rest offsets of its
    nearest targeted joints below it onto their targets (Kabsch; one joint: the smallest
    rotation), given its parent's rotation."""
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


def jerk(pos: torch.Tensor) -> float:
    """Mean magnitude of the third difference of joint positions (mm / frame³)."""
    if pos.shape[0] < 4:
        return 0.0
    j = pos[3:] - 3 * pos[2:-1] + 3 * pos[1:-2] - pos[:-3]
    return float(j.norm(dim=-1).mean() * 1000)
