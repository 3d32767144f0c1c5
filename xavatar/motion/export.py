"""``xavatar motion export``: a take folder → BVH or AMASS-style npz.

* **BVH**: the body model's whole skeleton under its own bone names (Anny: 105 bones, SMPL-X:
  55 joints), rest pose = the model's rest skeleton for the take's shape (all rotations zero:
  Anny's A-pose, SMPL-X's T-pose with flat hands), centimetres, Y up, +Z forward, every joint
  ``Zrotation Xrotation Yrotation``, the root with positions first.  Expressions do not travel
  in a BVH.
* **npz** (AMASS style, Z up like AMASS): SMPL-X takes write AMASS's SMPL-X keys (``poses``
  (T, 165) with absolute hands, ``trans``, ``root_orient``, ``pose_body``, ``pose_hand``,
  ``pose_jaw``, ``pose_eye``, ``betas``, ``expression``, ``gender``, ``mocap_frame_rate``,
  ``surface_model_type`` "smplx"); Anny takes write ``surface_model_type`` "anny", ``poses``
  (T, 3·105: every bone's absolute local axis-angle, in bone order), ``trans``, ``bone_names``,
  ``phenotype``, ``expression`` (T, 52), ``expression_labels`` and ``mocap_frame_rate``.
"""

import json
from pathlib import Path

import numpy as np
import torch

from xavatar.body.base import BodyModel, BodyParams
from xavatar.data.params import anny_sizes, check_param_magnitudes, params_from_dicts
from xavatar.data.xhumans import SMPLX_KEYS, read_params_pkl
from xavatar.errors import DataError, XAvatarError
from xavatar.io import check_writable_dir
from xavatar.motion.bvh import write_bvh
from xavatar.motion.importer import DEFAULT_FPS, REPORT_FILE, body_for
from xavatar.motion.kinematics import body_rotations, rest_joints, to_axis_angle, to_matrix

#: AMASS Z-up world → xavatar Y-up world is R_x(−90°); export applies the inverse.
Y_UP_TO_Z_UP = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def read_take(
    take: str | Path,
    body_model_dir: str | Path | None = None,
    like: str | Path | None = None,
) -> tuple[BodyModel, BodyParams, float]:
    """A take folder (ANNY/ or SMPLX/ parameter files) → its body model (shape from
    ``import_report.json``, the subject around it, or ``like``), parameters and frame rate."""
    take = Path(take)
    subs = [s for s in ("ANNY", "SMPLX") if (take / s).is_dir()]
    if not subs:
        raise DataError(f"{take} is not a take folder (no ANNY/ or SMPLX/ parameter folder)")
    sub = subs[0]
    name = "anny" if sub == "ANNY" else "smplx"
    files = sorted((take / sub).glob("*.pkl"))
    if not files:
        raise DataError(f"{take / sub}: no parameter .pkl files")
    fps, shape = DEFAULT_FPS, None
    report = take / REPORT_FILE
    if report.is_file():
        try:
            meta = json.loads(report.read_text())
            fps = float(meta.get("fps") or DEFAULT_FPS)
            shape = meta.get("body", {}).get("shape")
        except (ValueError, TypeError, AttributeError) as exc:
            raise DataError(f"{report} is not a valid import report ({exc})") from exc
    if like is None and shape is None:
        subject = take.parent.parent
        if (subject / "body_model.json").is_file() or (subject / "mean_shape_smplx.npy").is_file():
            like = subject
    body, _ = body_for(name, body_model_dir, like)
    if shape is not None and like is None:
        from xavatar.body import create_body_model

        body = create_body_model(name, body_model_dir, shape=torch.tensor(shape))
    sizes = SMPLX_KEYS if name == "smplx" else anny_sizes(body)
    params = params_from_dicts([read_params_pkl(f, sizes) for f in files], body)
    return body, check_param_magnitudes(params, body, files), fps


def export_take(
    take: str | Path,
    fmt: str,
    out: str | Path,
    body_model_dir: str | Path | None = None,
    like: str | Path | None = None,
    fps: float | None = None,
    force: bool = False,
) -> dict:
    """Write the take as ``fmt`` ("bvh" or "npz") to the file ``out``; returns a summary."""
    if fmt not in ("bvh", "npz"):
        raise XAvatarError(f"unknown --format {fmt!r}; use bvh or npz")
    out = Path(out)
    if out.suffix.lower() != f".{fmt}":
        raise XAvatarError(f"--out {out} should end in .{fmt}")
    if out.exists() and not force:
        raise XAvatarError(f"{out} already exists; pass --force to overwrite it")
    if out.is_dir():
        raise XAvatarError(f"--out {out} is a folder; name a .{fmt} file")
    body, params, take_fps = read_take(take, body_model_dir, like)
    fps = fps or take_fps
    check_writable_dir(out.parent, "--out", target=out)
    if fmt == "bvh":
        write_body_bvh(out, body, params, fps)
    else:
        write_body_npz(out, body, params, fps)
    return {"frames": params.batch_size, "fps": fps, "body": body.name, "out": str(out)}


def _skeleton(body: BodyModel, params: BodyParams):
    rest = rest_joints(body).numpy()
    with torch.no_grad():
        rot = to_matrix(body_rotations(body, params).double()).numpy()
    root = rest[0] + params.transl.detach().double().numpy()
    return rest, rot, root


def write_body_bvh(path: str | Path, body: BodyModel, params: BodyParams, fps: float) -> None:
    """The body's whole skeleton and motion as BVH (see the module docstring)."""
    rest, rot, root = _skeleton(body, params)
    write_bvh(path, body.bone_names, body.parents, rest, rot, root, fps)


def _to_z_up(body: BodyModel, params: BodyParams) -> tuple[np.ndarray, np.ndarray]:
    """Root orientation and translation with the whole body rotated into a Z-up world about
    the origin (the inverse of :func:`xavatar.data.params.z_up_to_y_up`)."""
    rx = Y_UP_TO_Z_UP
    with torch.no_grad():
        pelvis = body(body.zero_params(1), validate=False).joints[0, 0]
        root = rx @ to_matrix(params.global_orient)
        transl = (pelvis + params.transl) @ rx.T - pelvis
    return to_axis_angle(root).numpy(), transl.numpy()


def write_body_npz(path: str | Path, body: BodyModel, params: BodyParams, fps: float) -> None:
    """The take as an AMASS-style npz (see the module docstring)."""
    with torch.no_grad():
        aa = body_rotations(body, params).numpy()  # (T, J, 3) absolute
    root, trans = _to_z_up(body, params)
    aa[:, 0] = root
    t = params.batch_size
    common = {"trans": trans.astype(np.float32), "mocap_frame_rate": np.float64(fps),
              "expression": params.expression.detach().numpy().astype(np.float32)}  # fmt: skip
    if body.name == "smplx":
        poses = aa.reshape(t, -1).astype(np.float32)  # 55 × 3 = 165, hands absolute
        np.savez(path, poses=poses, root_orient=poses[:, :3], pose_body=poses[:, 3:66],
                 pose_jaw=poses[:, 66:69], pose_eye=poses[:, 69:75], pose_hand=poses[:, 75:],
                 betas=body.subject_shape[0].numpy().astype(np.float32),
                 gender=np.str_(getattr(body, "gender", "neutral")),
                 surface_model_type=np.str_("smplx"), **common)  # fmt: skip
    else:
        np.savez(path, poses=aa.reshape(t, -1).astype(np.float32),
                 bone_names=np.array(body.bone_names), surface_model_type=np.str_("anny"),
                 phenotype=body.subject_shape[0].numpy().astype(np.float32),
                 expression_labels=np.array(body.expression_labels), **common)  # fmt: skip
