"""Fitting the SMPLX+D baseline: one mean rest-space offset per body vertex from the train scans.

Per training frame every posed registration vertex is matched to its closest point on the scan
surface; the offset is rotated back to rest space with the vertex's blended rotation and
averaged over frames (offsets longer than ``max_offset`` — a vertex whose closest scan point
belongs to another limb — are left out of that frame's mean).  Vertex colours: mean of the
atlas-baked scan colour at the closest scan vertex.  Run folder::

    RUN/config.json        format, RunSpec with method "smplx-d"
    RUN/displacements.npz  offsets (V, 3), colors (V, 3), frames (V,) frames averaged
"""

import json
import logging
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from tqdm import tqdm

from xavatar.data.params import read_take_params
from xavatar.data.xhumans import Subject, read_scan_pkl
from xavatar.errors import XAvatarError
from xavatar.io import require_empty_dir
from xavatar.model.displaced import DisplacedBody, vertex_rotations
from xavatar.train.data import open_subject_body
from xavatar.train.trainer import RUN_FORMAT, RunSpec, build_body

log = logging.getLogger(__name__)
DISPLACEMENTS_FILE = "displacements.npz"


def fit_displacements(
    subject: Subject, body, split: str = "train", max_offset: float = 0.1, every: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean rest-space offsets (V, 3), colours (V, 3) in [0, 1] and per-vertex frame counts."""
    n = body.num_vertices
    sum_d = np.zeros((n, 3))
    sum_c = np.zeros((n, 3))
    count = np.zeros(n)
    takes = subject.all_takes(split)
    total = sum(len(t.frames[::every]) for t in takes)
    bar = tqdm(total=total, desc="smplx-d fit", unit="frame", disable=None)
    for take in takes:
        params = read_take_params(take, body)
        with torch.no_grad():
            out = body(params)
            rot = vertex_rotations(body, out.rest_transforms).double()
        for i, frame in enumerate(take.frames):
            if i % every:
                continue
            scan = read_scan_pkl(take.mesh_file(frame))
            mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
            v = out.vertices[i].double().numpy()
            closest, dist, _ = trimesh.proximity.closest_point(mesh, v)
            ok = dist < max_offset
            d_posed = torch.from_numpy(closest - v)
            d_rest = torch.linalg.solve(rot[i], d_posed[..., None])[..., 0].numpy()
            sum_d[ok] += d_rest[ok]
            count += ok
            colors = take.scan_colors(frame, scan)
            if colors is not None:
                nearest = cKDTree(scan.vertices).query(closest)[1]
                sum_c[ok] += colors[nearest[ok]] / 255.0
            else:
                sum_c[ok] += 0.5
            bar.update(1)
    bar.close()
    seen = np.maximum(count, 1)[:, None]
    offsets = np.where(count[:, None] > 0, sum_d / seen, 0.0)
    colors = np.where(count[:, None] > 0, sum_c / seen, 0.5)
    return offsets.astype(np.float32), colors.astype(np.float32), count.astype(np.int32)


def train_displacements(
    data: str | Path,
    out: str | Path,
    body: str | None = None,
    body_model_dir: str | Path | None = None,
    force: bool = False,
    every: int = 1,
) -> dict:
    """Fit SMPLX+D on a subject's train scans and write a run folder ``xavatar animate`` reads."""
    out, data = Path(out), Path(data)
    require_empty_dir(out, force, "pass --force to overwrite it")
    t0 = time.perf_counter()
    subject = Subject.open(data)
    body_dir = Path(body_model_dir) if body_model_dir else None
    body_model = open_subject_body(subject, body, body_dir)
    offsets, colors, count = fit_displacements(subject, body_model, every=every)
    gender = subject.gender if subject.gender in ("male", "female") else "neutral"
    spec = RunSpec(
        str(data.resolve()),
        "scan",
        body_model.name,
        str(body_dir) if body_dir else None,
        {},
        "smplx-d",
        [float(x) for x in subject.shape],
        gender,
    )
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / DISPLACEMENTS_FILE, offsets=offsets, colors=colors, frames=count)
    (out / "config.json").write_text(
        json.dumps({"format": RUN_FORMAT, "run": asdict(spec)}, indent=1)
    )
    seconds = time.perf_counter() - t0
    norm = np.linalg.norm(offsets, axis=1)
    log.info(
        "smplx-d: %d vertices, mean |offset| %.1f mm, max %.1f mm, %d never matched (%.1f s)",
        len(norm),
        1000 * norm.mean(),
        1000 * norm.max(),
        int((count == 0).sum()),
        seconds,
    )
    return {
        "seconds": seconds,
        "mean_offset_mm": float(1000 * norm.mean()),
        "unmatched": int((count == 0).sum()),
    }


def load_displaced(run: str | Path, spec: RunSpec) -> DisplacedBody:
    """The SMPLX+D model of a run folder written by :func:`train_displacements`."""
    path = Path(run) / DISPLACEMENTS_FILE
    if not path.exists():
        raise XAvatarError(f"{run}: an smplx-d run without {DISPLACEMENTS_FILE}")
    with np.load(path) as z:
        offsets, colors = torch.from_numpy(z["offsets"]), torch.from_numpy(z["colors"])
    body = build_body(spec)
    if offsets.shape[0] != body.num_vertices:
        raise XAvatarError(
            f"{path}: {offsets.shape[0]} offsets for a body model with {body.num_vertices} vertices"
        )
    return DisplacedBody(body, offsets, colors)
