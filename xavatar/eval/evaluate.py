"""``xavatar evaluate``: metrics of predicted meshes against a subject's ground-truth scans.

Predictions: ``PRED/<Take>/NNNN_def.ply`` (one folder per take of the split, frames in order,
as ``xavatar animate`` writes them) — or ``PRED/NNNN_def.ply`` when the split has one take.
Part labels come from the nearest vertex of each frame's registration mesh (``ANNY/*.ply`` or
``SMPLX/*.ply``) and the body model's per-vertex labels.
"""

import json
import logging
from pathlib import Path

import numpy as np
import torch
import trimesh

from xavatar.data.xhumans import Subject, read_atlas_pkl, read_scan_pkl
from xavatar.errors import DataError, XAvatarError
from xavatar.eval.images import IMAGE_METRICS, IMAGE_PARTS, frame_image_metrics
from xavatar.eval.metrics import METRICS, PARTS, frame_metrics, nanmean
from xavatar.io import check_writable_dir
from xavatar.progress import Progress

log = logging.getLogger(__name__)


def pred_files(pred: Path, takes) -> dict[str, list[Path]]:
    """The predicted meshes (``*_def.ply``) of each take, one per ground-truth frame."""
    out = {}
    for take in takes:
        folder = pred / take.name if (pred / take.name).is_dir() else pred
        if folder == pred and len(takes) > 1:
            raise DataError(
                f"{pred}: expected one folder per take ({', '.join(t.name for t in takes)})"
            )
        files = sorted(folder.glob("*_def.ply"))
        if len(files) != len(take.frames):
            raise DataError(
                f"{folder}: {len(files)} predicted meshes but take {take.name} has "
                f"{len(take.frames)} ground-truth frames — the frame lists must match one to one"
            )
        out[take.name] = files
    return out


def _output_paths(json_path: Path, force: bool) -> tuple[Path, Path]:
    """``--json`` and the per-frame ``.npz`` beside it, checked before any metric is computed:
    the name must end in .json (so the two never coincide), neither may exist without
    ``force``, and the folder must be writable (created if needed)."""
    if json_path.suffix.lower() != ".json":
        raise XAvatarError(
            f"--json {json_path} must end in .json (the per-frame arrays are written beside "
            f"it as {json_path.with_suffix('.npz').name})"
        )
    npz_path = json_path.with_suffix(".npz")
    for p in (json_path, npz_path):
        if p.is_dir():
            raise XAvatarError(f"--json: {p} is a folder")
        if p.exists() and not force:
            raise XAvatarError(f"{p} exists; pass --force to overwrite it")
    check_writable_dir(json_path.parent, "--json", json_path)
    return json_path, npz_path


def _read_prediction(path: Path) -> trimesh.Trimesh:
    """A predicted mesh, with one-line errors for unreadable, empty or non-finite ones."""
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:
        raise DataError(f"{path} is not a readable mesh ({exc})") from exc
    if len(mesh.faces) == 0:
        raise DataError(f"{path}: empty mesh")
    bad = int((~np.isfinite(np.asarray(mesh.vertices))).any(1).sum())
    if bad:
        raise DataError(f"{path}: {bad} of {len(mesh.vertices)} vertices are NaN/inf")
    return mesh


def registration_vertices(take, frame: int, body) -> np.ndarray:
    """The frame's registration (V, 3): its PLY, else the body model posed from the take's
    registration parameters; a vertex count other than the body model's is an error."""
    reg_file = take.registration_ply(frame)
    if reg_file.exists():
        reg = np.asarray(trimesh.load(reg_file, process=False).vertices)
    else:  # pose the body model from the registration parameters
        from xavatar.data.params import read_take_params

        p = read_take_params(take, body)[take.frames.index(frame)]
        with torch.no_grad():
            reg = body(p).vertices[0].numpy()
    if len(reg) != body.num_vertices:
        raise DataError(f"{reg_file}: {len(reg)} vertices, the body model has {body.num_vertices}")
    return reg


def evaluate(
    pred: str | Path,
    gt: str | Path,
    split: str = "test",
    json_path: str | Path | None = None,
    body_model_dir: str | Path | None = None,
    samples: int = 10_000,
    force: bool = False,
    views: int = 4,
    image_size: int = 512,
) -> dict:
    """Per-frame and mean metrics; writes ``json_path`` (means + per frame) and, beside it,
    ``<json>.npz`` with the per-frame arrays.

    ``views`` > 0 adds the texture metrics of :mod:`xavatar.eval.images` (``<part>/psnr``,
    ``<part>/ssim``) from that many ``image_size``² unshaded views per frame; 0 skips them."""
    from xavatar.data.subject_body import open_subject_body

    if samples < 1:
        raise XAvatarError(f"--samples must be ≥ 1 (surface samples per mesh), got {samples}")
    if views < 0 or (views and image_size < 32):
        raise XAvatarError(
            f"--views must be ≥ 0 and --image-size ≥ 32, got {views} and {image_size}"
        )
    pred = Path(pred)
    if not pred.is_dir():
        raise XAvatarError(f"--pred {pred} is not a folder")
    subject = Subject.open(gt)
    takes = subject.all_takes(split)
    files = pred_files(pred, takes)
    npz_path = None
    if json_path is not None:
        json_path, npz_path = _output_paths(Path(json_path), force)
    body = open_subject_body(subject, None, Path(body_model_dir) if body_model_dir else None)
    labels = body.part_labels.numpy()
    rows = []
    total = sum(len(t.frames) for t in takes)
    bar = Progress(desc="evaluate", total=total, unit="frame")
    for take in takes:
        for frame, path in zip(take.frames, files[take.name], strict=True):
            pm = _read_prediction(path)
            scan = read_scan_pkl(take.mesh_file(frame))
            gm = trimesh.Trimesh(scan.vertices, scan.faces)
            reg = registration_vertices(take, frame, body)
            m = frame_metrics(pm, gm, reg, labels, samples=samples, seed=frame)
            if views:
                atlas = take.atlas_file(frame)
                if atlas.exists() and scan.uvs is not None:
                    # unprocessed: the scan's UV seams split vertices processing would merge
                    textured = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
                    m.update(frame_image_metrics(pm, textured, read_atlas_pkl(atlas), scan.uvs,
                                                 reg, labels, views, image_size))  # fmt: skip
                else:  # an untextured scan has no colours to compare with
                    m.update({f"{p}/{k}": float("nan") for p in IMAGE_PARTS
                              for k in IMAGE_METRICS})  # fmt: skip
            rows.append({"take": take.name, "frame": frame, **m})
            bar.update(1)
    bar.close()
    keys = [f"{p}/{m}" for p in PARTS for m in METRICS]
    if views:
        keys += [f"{p}/{m}" for p in IMAGE_PARTS for m in IMAGE_METRICS]
    mean = {k: nanmean([r[k] for r in rows]) for k in keys}
    result = {"split": split, "frames": len(rows), "mean": mean, "per_frame": rows}
    if json_path is not None:
        json_path.write_text(json.dumps(result, indent=1))
        arrays = {k.replace("/", "_"): np.array([r[k] for r in rows]) for k in keys}
        np.savez(npz_path, **arrays)
    return result
