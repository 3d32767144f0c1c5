"""Motion ``.npz`` files: xavatar's Anny export, AMASS / GRAB SMPL-X and SMPL-H, joint positions.

Which kind a file is, is read from its keys:

* ``surface_model_type`` "anny" → our Anny export (:mod:`xavatar.motion.export`).
* ``poses`` (T, 165 | 156) + ``trans``, or the split keys ``root_orient``, ``pose_body``,
  ``pose_hand`` (+ ``pose_jaw``, ``pose_eye``) → AMASS / GRAB SMPL-X or SMPL-H (Z up; hands
  absolute).  The source skeleton's rest joints come from the user's SMPL-X files when the
  target is SMPL-X (or ``body_model_dir`` is given), otherwise from :data:`SMPLX_TEMPLATE`, an
  approximate T-pose of an average adult (the rotations are exact, bone lengths approximate).
  The template's legs are not the subject's, so the scaled hip height would leave the target's
  feet a few cm above or below the floor: the motion is moved so that the target's lowest sole
  over the sequence is on AMASS's floor (z = 0; mocap floors are calibrated there).
* ``joints`` (T, J, 3) + ``names`` (J,) (+ ``fps``, ``up`` "y" | "z") → fitted by inverse
  kinematics (:mod:`xavatar.motion.fit`).
"""

from pathlib import Path

import numpy as np
import torch

from xavatar.body.base import BodyModel, BodyParams
from xavatar.errors import DataError
from xavatar.motion.kinematics import rest_joints, to_matrix
from xavatar.motion.retarget import SourceMotion, retarget
from xavatar.motion.skeletons import SMPLX_JOINTS, SMPLX_PARENTS

#: AMASS Z-up world → xavatar Y-up world: R_x(−90°).
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

_HALF = {  # left side and centre joints of an approximate SMPL-X T-pose (m, Y up, +Z forward)
    "pelvis": (0.0, -0.35, 0.01), "left_hip": (0.06, -0.44, 0.0), "spine1": (0.0, -0.24, -0.01),
    "left_knee": (0.10, -0.82, 0.0), "spine2": (0.0, -0.11, 0.01),
    "left_ankle": (0.09, -1.22, -0.04), "spine3": (0.0, -0.06, 0.01),
    "left_foot": (0.12, -1.28, 0.08), "neck": (0.0, 0.16, -0.02),
    "left_collar": (0.07, 0.08, 0.0), "head": (0.0, 0.24, 0.03),
    "left_shoulder": (0.17, 0.11, -0.02), "left_elbow": (0.43, 0.09, -0.03),
    "left_wrist": (0.68, 0.09, -0.02), "jaw": (0.0, 0.21, 0.06),
    "left_eye_smplhf": (0.03, 0.29, 0.09),
    "left_index1": (0.78, 0.085, 0.02), "left_index2": (0.815, 0.085, 0.02),
    "left_index3": (0.84, 0.085, 0.02), "left_middle1": (0.785, 0.085, 0.0),
    "left_middle2": (0.825, 0.085, 0.0), "left_middle3": (0.855, 0.085, 0.0),
    "left_pinky1": (0.76, 0.08, -0.04), "left_pinky2": (0.785, 0.08, -0.04),
    "left_pinky3": (0.805, 0.08, -0.04), "left_ring1": (0.775, 0.085, -0.02),
    "left_ring2": (0.81, 0.085, -0.02), "left_ring3": (0.835, 0.085, -0.02),
    "left_thumb1": (0.71, 0.075, 0.03), "left_thumb2": (0.735, 0.07, 0.05),
    "left_thumb3": (0.76, 0.065, 0.06),
}  # fmt: skip
#: (55, 3) approximate SMPL-X rest joints (T-pose, flat hands), used without SMPL-X files.
SMPLX_TEMPLATE = np.array([
    _HALF[n] if n in _HALF else
    (-_HALF["left" + n[5:]][0], *_HALF["left" + n[5:]][1:])
    for n in SMPLX_JOINTS
])  # fmt: skip


def _load(path: Path) -> dict:
    import zipfile

    if not zipfile.is_zipfile(path):  # np.load would take any other file for a pickle
        raise DataError(f"{path} is not a readable .npz (not a zip archive of arrays)")
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except ValueError as exc:
        raise DataError(
            f"{path}: holds pickled objects, which xavatar does not load ({exc})"
        ) from None
    except Exception as exc:
        raise DataError(f"{path} is not a readable .npz ({exc})") from exc


def _float(path: Path, data: dict, key: str, shape: tuple) -> np.ndarray:
    if key not in data:
        raise DataError(f"{path}: missing {key!r} (keys: {', '.join(sorted(data))})")
    try:
        a = np.asarray(data[key], np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{path}: {key} is not numeric") from None
    want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    if a.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, a.shape, strict=True)
    ):
        raise DataError(f"{path}: {key} must have shape {want}, got {a.shape}")
    if not np.isfinite(a).all():
        raise DataError(f"{path}: {key} contains NaN/inf")
    return a


def _fps(data: dict, fallback: float = 30.0) -> float:
    for key in ("mocap_frame_rate", "mocap_framerate", "fps", "frame_rate"):
        if key in data:
            try:
                v = float(np.asarray(data[key]).reshape(-1)[0])
            except (TypeError, ValueError, IndexError):
                continue
            if np.isfinite(v) and v > 0:
                return v
    return fallback


def npz_params(path: str | Path, body: BodyModel, fps: float | None) -> tuple[BodyParams, dict]:
    """A motion npz of any supported kind → BodyParams for ``body`` and a report."""
    path = Path(path)
    data = _load(path)
    kind = str(data.get("surface_model_type", "")).lower()
    if kind == "anny":
        source = _anny_source(path, data)
    elif "joints" in data:
        from xavatar.motion.fit import fit_joint_positions

        return fit_joint_positions(path, data, body, fps)
    elif "poses" in data or "root_orient" in data:
        source = _amass_source(path, data, body)
    else:
        raise DataError(
            f"{path}: not a motion npz xavatar knows (keys: {', '.join(sorted(data))}); expected "
            "AMASS poses + trans, root_orient/pose_body/pose_hand, joints + names, or an "
            "xavatar Anny export"
        )
    from xavatar.motion.importer import resample

    source = resample(source, fps)
    params, report = retarget(source, body)
    report["source"] = source.source
    report["fps"] = source.fps
    return params, report


def _frames(path: Path, arrays: dict[str, np.ndarray]) -> int:
    counts = {k: len(v) for k, v in arrays.items()}
    t = next(iter(counts.values()))
    for k, n in counts.items():
        if n != t:
            first = next(iter(counts))
            raise DataError(f"{path}: {k} has {n} frames, {first} has {t}")
    if t == 0:
        raise DataError(f"{path}: the motion has no frames")
    return t


def _z_up_source(names, parents, rest, aa, trans, fps, notes, label, floor=None) -> SourceMotion:
    """Z-up axis-angle motion (T, J, 3) with translation → a Y-up :class:`SourceMotion`
    (``floor``: see :attr:`SourceMotion.floor`)."""
    rot = to_matrix(torch.from_numpy(aa)).numpy()
    c = Z_UP_TO_Y_UP
    rot[:, 0] = c @ rot[:, 0]
    root = (rest[0] + trans) @ c.T  # the rest skeleton is Y up already
    return SourceMotion(list(names), list(parents), rest, rot, root, fps, notes, label, floor)


def _anny_source(path: Path, data: dict) -> SourceMotion:
    from xavatar.body import create_body_model

    pheno = _float(path, data, "phenotype", (None,))
    names = [str(n) for n in np.asarray(data.get("bone_names", []))]
    src = create_body_model("anny", shape=torch.from_numpy(pheno).float())
    if names != src.bone_names:
        raise DataError(f"{path}: bone_names do not match this Anny rig ({len(names)} bones)")
    j = len(names)
    poses = _float(path, data, "poses", (None, 3 * j)).reshape(-1, j, 3)
    trans = _float(path, data, "trans", (None, 3))
    _frames(path, {"poses": poses, "trans": trans})
    rest = rest_joints(src).numpy()
    return _z_up_source(names, src.parents, rest, poses, trans, _fps(data), [],
                        f"xavatar Anny npz, {len(poses)} frames")  # fmt: skip


def _amass_source(path: Path, data: dict, body: BodyModel) -> SourceMotion:
    if "poses" in data:
        poses = _float(path, data, "poses", (None, None))
        if poses.shape[1] not in (156, 165):
            raise DataError(
                f"{path}: poses must have 165 (SMPL-X) or 156 (SMPL-H) columns, got "
                f"{poses.shape[1]}"
            )
        trans = _float(path, data, "trans", (None, 3))
        t = _frames(path, {"poses": poses, "trans": trans})
        aa = np.zeros((t, 55, 3))
        if poses.shape[1] == 165:
            aa[:] = poses.reshape(t, 55, 3)
            kind = "SMPL-X"
        else:  # SMPL-H: root, 21 body, 15 + 15 hand joints
            p = poses.reshape(t, 52, 3)
            aa[:, :22], aa[:, 25:] = p[:, :22], p[:, 22:]
            kind = "SMPL-H"
    else:
        parts = {"root_orient": 3, "pose_body": 63, "pose_hand": 90}
        arrays = {k: _float(path, data, k, (None, n)) for k, n in parts.items()}
        trans = _float(path, data, "trans", (None, 3))
        for key, n in (("pose_jaw", 3), ("pose_eye", 6)):
            if key in data:
                arrays[key] = _float(path, data, key, (None, n))
        t = _frames(path, {**arrays, "trans": trans})
        aa = np.zeros((t, 55, 3))
        aa[:, 0] = arrays["root_orient"]
        aa[:, 1:22] = arrays["pose_body"].reshape(t, 21, 3)
        aa[:, 25:] = arrays["pose_hand"].reshape(t, 30, 3)
        if "pose_jaw" in arrays:
            aa[:, 22] = arrays["pose_jaw"]
        if "pose_eye" in arrays:
            aa[:, 23:25] = arrays["pose_eye"].reshape(t, 2, 3)
        kind = "SMPL-X"
    notes, floor = [], None
    if body.name == "smplx":
        from xavatar.body import create_body_model

        betas = np.zeros(10)
        if "betas" in data:
            b = np.asarray(data["betas"], np.float64).reshape(-1)[:10]
            betas[: len(b)] = b
        src = create_body_model("smplx", body.model_file, gender="neutral",
                                shape=torch.from_numpy(betas).float())  # fmt: skip
        rest = rest_joints(src).numpy()
    else:
        rest = SMPLX_TEMPLATE.copy()
        notes.append("source skeleton: xavatar's approximate SMPL-X T-pose (no SMPL-X files); "
                     "lowest sole put on the floor z = 0")  # fmt: skip
        floor = 0.0
    return _z_up_source(SMPLX_JOINTS, SMPLX_PARENTS, rest, aa, trans, _fps(data), notes,
                        f"AMASS {kind} npz, {t} frames", floor)  # fmt: skip
