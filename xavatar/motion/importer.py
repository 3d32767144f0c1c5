"""``xavatar motion import``: a motion file → a take folder that ``xavatar animate`` reads.

::

    TAKE/ANNY/mesh-fXXXXX_anny.pkl (+ .ply)     Anny parameters and posed body, as synth writes
    TAKE/SMPLX/mesh-fXXXXX_smplx.pkl (+ .ply)   X-Humans SMPL-X keys (with --body smplx)
    TAKE/import_report.json                     source, family, mapping, fps, errors, shape

Sources: BVH (``.bvh``), xavatar / AMASS / GRAB npz (``.npz``: see :mod:`xavatar.motion.npz`),
and ARKit face curves (``--face FACE.csv``, or a ``.csv`` alone for a face-only take).
"""

import json
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from xavatar.body import create_body_model
from xavatar.body.base import BodyModel, BodyParams
from xavatar.data.params import params_to_dicts
from xavatar.data.xhumans import write_params_pkl
from xavatar.errors import DataError, XAvatarError
from xavatar.io import prepare_output_dir
from xavatar.motion.arkit import read_arkit_csv
from xavatar.motion.bvh import read_bvh
from xavatar.motion.kinematics import resample_linear, resample_rotations, resample_times
from xavatar.motion.retarget import SourceMotion, finger_error_split, retarget
from xavatar.progress import Progress

#: Frame rate of imported takes unless --fps says otherwise (X-Humans takes are 30 fps).
DEFAULT_FPS = 30.0
REPORT_FILE = "import_report.json"


def bvh_source(path: str | Path, fps: float | None) -> SourceMotion:
    """A BVH file as a :class:`SourceMotion`, resampled to ``fps`` (None: the file's rate)."""
    bvh = read_bvh(path)
    rot, root, notes = bvh.local_rotations()
    label = f"BVH, {bvh.num_frames} frames at {bvh.fps:.4g} fps"
    source = SourceMotion(bvh.names, bvh.parents, bvh.rest_positions(), rot, root, bvh.fps,
                          notes, source=label)  # fmt: skip
    return resample(source, fps)


def resample(source: SourceMotion, fps: float | None) -> SourceMotion:
    if fps is None or abs(fps - source.fps) < 1e-5 * fps or len(source.rotations) < 2:
        return source
    if not np.isfinite(fps) or fps <= 0:
        raise XAvatarError(f"--fps must be a positive number, got {fps}")
    at = resample_times(len(source.rotations), source.fps, fps)
    source.rotations = resample_rotations(source.rotations, at)
    source.root = resample_linear(source.root, at)
    source.fps = fps
    return source


def body_for(
    body: str, body_model_dir: str | Path | None = None, like: str | Path | None = None
) -> tuple[BodyModel, dict]:
    """The target body model, shaped like the subject or run ``like`` (default shape if None);
    returns it and a description for the report."""
    shape, gender, source = None, "neutral", "default"
    if like is not None:
        like = Path(like)
        if (like / "config.json").is_file():
            from xavatar.run import read_run_record

            record = read_run_record(like)
            if record.body.name != body:
                raise XAvatarError(f"--like {like}: the run uses {record.body.name}, not {body}")
            shape, gender = record.body.shape, record.body.gender
            if body == "smplx" and body_model_dir is None and record.body.model_dir:
                body_model_dir = record.body.model_dir
        else:
            from xavatar.data.xhumans import Subject

            subject = Subject.open(like)
            if subject.body_model != body:
                raise XAvatarError(
                    f"--like {like}: the subject uses {subject.body_model}, not {body}"
                )
            shape, gender = subject.shape.tolist(), subject.gender
        source = str(like)
    kwargs = {"gender": gender if gender in ("male", "female") else "neutral"}
    if body != "smplx":
        kwargs = {}
    shape_t = None if shape is None else torch.tensor(shape)
    model = create_body_model(body, body_model_dir, shape=shape_t, **kwargs)
    return model, {"name": body, "shape": model.subject_shape[0].tolist(), "like": source,
                   "gender": kwargs.get("gender", "neutral")}  # fmt: skip


def motion_params(
    path: str | Path, body: BodyModel, fps: float | None = None, face: str | Path | None = None
) -> tuple[BodyParams, dict]:
    """Any supported motion file → BodyParams for ``body`` (its own shape) and a report.

    ``fps``: output frame rate (None: the source's).  ``face``: an ARKit CSV merged in (its
    curves resampled onto the body's frames)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"motion file {path} does not exist")
    start = time.perf_counter()
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        source = bvh_source(path, fps)
        params, report = retarget(source, body)
        out_fps = source.fps
        report["source"] = source.source
    elif suffix == ".npz":
        from xavatar.motion.npz import npz_params

        params, report = npz_params(path, body, fps)
        out_fps = report["fps"]
    elif suffix == ".csv":
        params, report, out_fps = None, {"source": "ARKit CSV (face only)"}, fps
        face, path = path, None
    else:
        raise DataError(f"{path}: unknown motion format {path.suffix!r} (use .bvh, .npz or .csv)")
    if face is not None:
        params, report, out_fps = _merge_face(face, body, params, report, out_fps)
    body.check_magnitudes(params)
    report["frames"] = params.batch_size
    report["fps"] = out_fps
    report["seconds"] = round(time.perf_counter() - start, 3)
    report["seconds_per_frame"] = report["seconds"] / max(params.batch_size, 1)
    return params, report


def _merge_face(
    face: str | Path, body: BodyModel, params: BodyParams | None, report: dict, fps: float | None
) -> tuple[BodyParams, dict, float | None]:
    """ARKit curves of ``face`` onto ``params`` (a rest body when None): Anny's 52 facial
    actions one to one; SMPL-X expression, jaw and eye poses through the least-squares map of
    :mod:`xavatar.motion.arkit_smplx` (which then replace those of the body motion)."""
    face_map = None
    if body.name == "anny":
        labels = body.expression_labels
    else:
        from xavatar.motion.arkit_smplx import smplx_face_map

        face_map = smplx_face_map(body)
        labels = face_map.labels
    curves, face_fps, missing = read_arkit_csv(face, labels, fps)
    if params is None:
        params = body.zero_params(len(curves))
        params.transl[:] = 0.0
        fps = face_fps
    n = params.batch_size
    if len(curves) < n:  # hold the last face for the remaining body frames
        curves = np.concatenate([curves, np.repeat(curves[-1:], n - len(curves), 0)])
    curves = curves[:n]
    entry = {"file": str(face), "frames": len(curves), "fps": face_fps, "actions_missing": missing}
    if face_map is None:
        params.expression = torch.from_numpy(curves.copy()).to(params.body_pose)
    else:
        expression, jaw, eyes = face_map.apply(curves)
        low, high = body.expression_range
        clipped = int(((expression < low) | (expression > high)).sum())
        params.expression = torch.from_numpy(np.clip(expression, low, high)).to(params.body_pose)
        params.jaw_pose = torch.from_numpy(jaw).to(params.body_pose)
        params.eye_pose = torch.from_numpy(eyes).to(params.body_pose)
        entry["smplx"] = {**face_map.report(), "expression_values_clipped": clipped}
    report["face"] = entry
    return params, report, fps


def _clean(report: dict) -> dict:
    out = {}
    for k, v in report.items():
        if k in ("source_positions", "target_positions", "pairs"):
            continue
        out[k] = v
    if "source_positions" in report:
        body_mm, finger_mm = finger_error_split(report)
        out["mean_joint_error_mm"] = {"body": round(body_mm, 2), "fingers": round(finger_mm, 2)}
        src, tgt = report["source_positions"], report["target_positions"]
        out["root_path_m"] = {"start": tgt[0, 0].tolist(), "end": tgt[-1, 0].tolist()}
        del src
    return out


def take_files(body: BodyModel, frames: int) -> tuple[str, list[str]]:
    sub = "ANNY" if body.name == "anny" else "SMPLX"
    suffix = sub.lower()
    names = []
    for f in range(1, frames + 1):
        names += [f"{sub}/mesh-f{f:05d}_{suffix}.pkl", f"{sub}/mesh-f{f:05d}_{suffix}.ply"]
    return sub, names


def write_take(out: Path, body: BodyModel, params: BodyParams, meshes: bool = True) -> None:
    """The parameter files (and posed meshes) of ``params`` under ``out/ANNY`` or ``out/SMPLX``."""
    sub, _ = take_files(body, params.batch_size)
    (out / sub).mkdir(parents=True, exist_ok=True)
    if body.name == "anny":
        dicts = params_to_dicts(params)
    else:
        dicts = _smplx_dicts(params, body)
    faces = body.faces.numpy()
    chunk = 32
    bar = Progress(desc="import", total=params.batch_size, unit="frame")
    for start in range(0, params.batch_size, chunk):
        part = params[start : start + chunk]
        vertices = None
        if meshes:
            with torch.no_grad():
                vertices = body(part).vertices.numpy()
        for k in range(part.batch_size):
            f = start + k + 1
            stem = out / sub / f"mesh-f{f:05d}_{sub.lower()}"
            write_params_pkl(stem.with_suffix(".pkl"), dicts[start + k])
            if vertices is not None:
                trimesh.Trimesh(vertices[k], faces, process=False).export(stem.with_suffix(".ply"))
            bar.update(1)
    bar.close()


def _smplx_dicts(params: BodyParams, body: BodyModel) -> list[dict[str, np.ndarray]]:
    a = {k: v.detach().cpu().numpy() for k, v in params.as_dict().items() if v is not None}
    betas = body.subject_shape[0].cpu().numpy()
    out = []
    for i in range(params.batch_size):
        out.append({
            "global_orient": a["global_orient"][i], "transl": a["transl"][i],
            "body_pose": a["body_pose"][i], "left_hand_pose": a["left_hand_pose"][i],
            "right_hand_pose": a["right_hand_pose"][i], "jaw_pose": a["jaw_pose"][i],
            "leye_pose": a["eye_pose"][i, :3], "reye_pose": a["eye_pose"][i, 3:],
            "expression": a["expression"][i], "betas": betas,
        })  # fmt: skip
    return out


def import_motion(
    path: str | Path,
    out: str | Path,
    body: str = "anny",
    body_model_dir: str | Path | None = None,
    like: str | Path | None = None,
    fps: float | None = DEFAULT_FPS,
    face: str | Path | None = None,
    force: bool = False,
    meshes: bool = True,
) -> dict:
    """Import a motion into the take folder ``out``; returns the report (also written to
    ``out/import_report.json``).  Nothing outside ``out`` is written; existing files of an
    earlier import are replaced only with ``force``."""
    if body not in ("anny", "smplx"):
        raise XAvatarError(f"unknown --body {body!r}; use anny or smplx")
    model, description = body_for(body, body_model_dir, like)
    params, report = motion_params(path, model, fps, face)
    _, names = take_files(model, params.batch_size)
    out = prepare_output_dir(out, [REPORT_FILE, *names], force=force)
    stale = sorted((out / names[0].split("/")[0]).glob("mesh-f*"))
    if stale and force:  # frames of a longer earlier import would join this take
        keep = {out / n for n in names}
        for p in stale:
            if p not in keep:
                p.unlink()
    write_take(out, model, params, meshes)
    report = {"input": str(path), "body": description, **_clean(report)}
    (out / REPORT_FILE).write_text(json.dumps(report, indent=1))
    return report
