"""Registration / motion parameter files → :class:`BodyParams`, for both body models.

* X-Humans SMPL-X pkl (``SMPLX/mesh-fXXXXX_smplx.pkl``): keys of ``SMPLX_KEYS``; hand poses are
  relative to the SMPL-X hand mean, as our SMPL-X backend expects; per-frame betas are ignored
  in favour of the subject's mean shape, as the official loaders do.
* Our Anny pkl (``ANNY/mesh-fXXXXX_anny.pkl``): the :class:`BodyParams` field names (see
  docs/data-format.md).
* AMASS / GRAB SMPL-X ``.npz``: ``trans, root_orient, pose_body, pose_hand (90), pose_jaw,
  pose_eye (6), betas, expression`` (Z-up; converted to Y-up, hand poses made mean-relative).
"""

from pathlib import Path

import numpy as np
import torch

from xavatar.body.base import BodyModel, BodyParams
from xavatar.body.lbs import axis_angle_to_matrix, matrix_to_axis_angle
from xavatar.data.xhumans import SMPLX_KEYS, Take, read_params_pkl
from xavatar.errors import BodyModelError, DataError

#: Fields of an Anny parameter file (shape lives in body_model.json, not per frame).
ANNY_FIELDS = ("global_orient", "transl", "body_pose", "left_hand_pose", "right_hand_pose",
               "jaw_pose", "eye_pose", "expression")  # fmt: skip


def anny_sizes(body: BodyModel) -> dict[str, int]:
    return {k: body.param_shapes[k][0] for k in ANNY_FIELDS}


def params_from_dicts(dicts: list[dict[str, np.ndarray]], body: BodyModel) -> BodyParams:
    """Stack per-frame parameter dicts (SMPL-X or Anny keys) into BodyParams (B = frames)."""
    if not dicts:
        raise DataError("no parameter frames")

    def stack(key):
        return torch.from_numpy(np.stack([d[key] for d in dicts]).astype(np.float32))

    if "leye_pose" in dicts[0]:  # SMPL-X file
        if body.name != "smplx":
            raise DataError("SMPL-X parameter files need the smplx body model (--body smplx)")
        eye = torch.cat([stack("leye_pose"), stack("reye_pose")], dim=-1)
    else:
        if body.name != "anny":
            raise DataError("Anny parameter files need the anny body model")
        eye = stack("eye_pose")
    return BodyParams(
        global_orient=stack("global_orient"), transl=stack("transl"), body_pose=stack("body_pose"),
        left_hand_pose=stack("left_hand_pose"), right_hand_pose=stack("right_hand_pose"),
        jaw_pose=stack("jaw_pose"), eye_pose=eye, expression=stack("expression"), shape=None,
    )  # fmt: skip


def read_take_params(take: Take, body: BodyModel) -> BodyParams:
    """All registrations of a take as one BodyParams batch, in frame order."""
    sizes = SMPLX_KEYS if take.params_dir == "SMPLX" else anny_sizes(body)
    files = [take.params_file(f) for f in take.frames]
    params = params_from_dicts([read_params_pkl(f, sizes) for f in files], body)
    return check_param_magnitudes(params, body, files)


def check_param_magnitudes(params: BodyParams, body: BodyModel, files: list[Path]) -> BodyParams:
    """``body.check_magnitudes`` on parameters read from ``files`` (one per frame, or one for
    all frames): a :class:`DataError` naming the file of the first frame out of range."""
    try:
        return body.check_magnitudes(params)
    except BodyModelError as exc:
        if len(files) != params.batch_size:
            raise DataError(f"{files[0]}: {exc}") from None
        for i, path in enumerate(files):
            try:
                body.check_magnitudes(params[i])
            except BodyModelError as frame_exc:
                raise DataError(f"{path}: {frame_exc}") from None
        raise


def params_to_dicts(params: BodyParams) -> list[dict[str, np.ndarray]]:
    """BodyParams (B frames) → per-frame dicts with the field names (Anny files)."""
    arrays = {k: getattr(params, k).detach().cpu().numpy() for k in ANNY_FIELDS}
    return [{k: v[i] for k, v in arrays.items()} for i in range(params.batch_size)]


def read_amass_npz(path: str | Path, body: BodyModel) -> BodyParams:
    """An AMASS / GRAB SMPL-X motion file → BodyParams in the xavatar frame (Y up).

    AMASS is Z-up: the whole body is rotated by R_x(−90°) about the world origin (root
    orientation and translation, the latter through the rest pelvis so that the rotation is
    rigid).  Hand poses are absolute in AMASS and made relative to the SMPL-X hand mean.
    """
    path = Path(path)
    if body.name != "smplx":
        raise DataError("AMASS/GRAB motions are SMPL-X: use the smplx body model")
    try:
        data = dict(np.load(path, allow_pickle=False))
    except FileNotFoundError:
        raise DataError(f"missing file {path}") from None
    except Exception as exc:
        raise DataError(f"{path} is not a readable .npz ({exc})") from exc
    need = {"trans": 3, "root_orient": 3, "pose_body": 63, "pose_hand": 90}
    for key, size in need.items():
        if key not in data:
            raise DataError(f"{path}: missing {key!r} (keys: {', '.join(sorted(data))})")
        a = np.asarray(data[key], np.float32)
        if a.ndim != 2 or a.shape[1] != size:
            raise DataError(f"{path}: {key} must have shape (T, {size}), got {a.shape}")
        if not np.isfinite(a).all():
            raise DataError(f"{path}: {key} contains NaN/inf")
    t = data["trans"].shape[0]
    for key in need:
        if data[key].shape[0] != t:
            raise DataError(f"{path}: {key} has {data[key].shape[0]} frames, trans has {t}")

    def opt(key, size):
        if key not in data:
            return torch.zeros(t, size)
        a = np.asarray(data[key], np.float32)
        if a.shape != (t, size) and not (a.ndim == 2 and a.shape[0] == t and a.shape[1] >= size):
            raise DataError(f"{path}: {key} must have shape ({t}, {size}), got {a.shape}")
        return torch.from_numpy(a[:, :size].copy())

    f = {k: torch.from_numpy(np.asarray(data[k], np.float32)) for k in need}
    hands = f["pose_hand"] - body.hands_mean  # absolute → mean-relative
    p = BodyParams(
        global_orient=f["root_orient"], transl=f["trans"], body_pose=f["pose_body"],
        left_hand_pose=hands[:, :45], right_hand_pose=hands[:, 45:], jaw_pose=opt("pose_jaw", 3),
        eye_pose=opt("pose_eye", 6), expression=opt("expression", body.n_expression), shape=None,
    )  # fmt: skip
    return z_up_to_y_up(check_param_magnitudes(p, body, [path]), body)


def z_up_to_y_up(params: BodyParams, body: BodyModel) -> BodyParams:
    """Rotate whole bodies by R_x(−90°) about the world origin (Z-up data → xavatar frame)."""
    rx = axis_angle_to_matrix(torch.tensor([-torch.pi / 2, 0.0, 0.0]))
    zero = body.zero_params(1)
    pelvis = body(zero, validate=False).joints[0, 0]  # rest root joint, transl = 0
    root = axis_angle_to_matrix(params.global_orient)
    params.global_orient = matrix_to_axis_angle(rx @ root)
    params.transl = (pelvis + params.transl) @ rx.T - pelvis
    return params


def params_to_file_dicts(params: BodyParams, body: BodyModel) -> list[dict[str, np.ndarray]]:
    """BodyParams (B frames) → per-frame dicts in the layout of the body model's parameter
    files: our Anny fields, or X-Humans SMPL-X keys (split eyes, the model's betas)."""
    if body.name == "anny":
        return params_to_dicts(params)
    a = {k: v.detach().cpu().numpy() for k, v in params.as_dict().items() if v is not None}
    betas = body.subject_shape[0].detach().cpu().numpy()
    return [{
        "global_orient": a["global_orient"][i], "transl": a["transl"][i],
        "body_pose": a["body_pose"][i], "left_hand_pose": a["left_hand_pose"][i],
        "right_hand_pose": a["right_hand_pose"][i], "jaw_pose": a["jaw_pose"][i],
        "leye_pose": a["eye_pose"][i, :3], "reye_pose": a["eye_pose"][i, 3:],
        "expression": a["expression"][i], "betas": betas,
    } for i in range(params.batch_size)]  # fmt: skip
