"""What the viewer shows: run folders (one, several, or a demo folder's runs/<method>/), the
motion to play (a take folder, a take name of the run's subject, or a motion file) and, when the
motion is a take with scans, the ground-truth scan of each frame.  No viser here."""

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from xavatar.animate.animator import load_motion
from xavatar.body.base import BodyParams
from xavatar.errors import XAvatarError
from xavatar.methods import METHODS, Animatable, load_run, run_label
from xavatar.run import RunRecord

_FRAME_RE = re.compile(r"mesh-f(\d+)")


@dataclass
class Entry:
    """One avatar column of the viewer."""

    label: str
    run: Path
    model: Animatable
    record: RunRecord
    motion_names: list[str] = field(default_factory=list)
    motion: BodyParams | None = None


def expand_runs(paths: list[Path]) -> list[Path]:
    """Run folders of ``paths``: a run folder is itself; a demo folder (with ``runs/``) gives its
    runs in the registry's order (baselines first)."""
    runs: list[Path] = []
    for p in paths:
        p = Path(p)
        if (p / "config.json").is_file():
            runs.append(p)
        elif (p / "runs").is_dir():
            found = [p / "runs" / m for m in METHODS if (p / "runs" / m / "config.json").is_file()]
            found += sorted(
                q for q in (p / "runs").iterdir()
                if (q / "config.json").is_file() and q not in found
            )  # fmt: skip
            if not found:
                raise XAvatarError(f"{p}/runs holds no run folders (runs/<method>/config.json)")
            runs += found
        elif not p.exists():
            raise XAvatarError(f"{p} does not exist (give a run folder or a demo folder)")
        else:
            raise XAvatarError(
                f"{p} is neither a run folder (config.json) nor a demo folder (runs/<method>/)"
            )
    if not runs:
        raise XAvatarError("nothing to view: give a run folder, a demo folder or --compare RUNS")
    return runs


def default_motion(paths: list[Path]) -> Path | None:
    """The first test take of a demo folder's subject (``DEMO/subject/test/<Take>``), if any."""
    for p in paths:
        test = Path(p) / "subject" / "test"
        if (Path(p) / "runs").is_dir() and test.is_dir():
            takes = sorted(q for q in test.iterdir() if q.is_dir())
            if takes:
                return takes[0]
    return None


def resolve_motion(motion: str | Path, record: RunRecord) -> Path:
    """A motion path, or the name of a take of the run's subject (test/ first, then train/)."""
    path = Path(motion)
    if path.exists():
        return path
    subject = Path(record.subject) if record.subject else None
    for split in ("test", "train"):
        if subject is not None and (subject / split / str(motion)).is_dir():
            return subject / split / str(motion)
    raise XAvatarError(
        f"motion {motion} is neither a file or folder nor a take of the run's subject {subject}"
    )


def load_entries(
    paths: list[Path], motion: str | Path | None, device: str = "cpu"
) -> tuple[list[Entry], Path | None]:
    """Load every run and the motion for each run's body model; → (entries, motion path)."""
    runs = expand_runs(paths)
    if motion is None:
        motion = default_motion(paths)
    entries = []
    for run in runs:
        model, record = load_run(run, device)
        label = run_label(record)
        entries.append(Entry(label, run, model, record))
    shapes = {tuple(sorted(e.model.body.param_shapes.items())) for e in entries}
    if len(shapes) > 1:
        raise XAvatarError("these runs use different body models; view them one at a time")
    for attempt in (lambda e, k: e.run.name, lambda e, k: f"{e.run.parent.name}/{e.run.name}",
                    lambda e, k: str(k + 1)):  # fmt: skip
        labels = [e.label for e in entries]
        if len(set(labels)) == len(labels):
            break
        for k, e in enumerate(entries):
            if labels.count(e.label) > 1:
                e.label = f"{e.label.split(' (')[0]} ({attempt(e, k)})"
    path = None
    if motion is not None:
        for e in entries:
            path = resolve_motion(motion, e.record)
            e.motion_names, e.motion = load_motion(path, e.model.body)
    return entries, path


class GroundTruth:
    """The scans of a take folder (``meshes_pkl/``), by motion frame name; None where absent."""

    def __init__(self, take_path: Path, names: list[str]) -> None:
        from xavatar.data.xhumans import Take

        self.names = names
        ids = [_FRAME_RE.match(n) for n in names]
        params_dir = "SMPLX" if (take_path / "SMPLX").is_dir() else "ANNY"
        self.frames = [int(m.group(1)) if m else None for m in ids]
        valid = [f for f in self.frames if f is not None]
        self.take = Take(take_path, "test", valid, params_dir)
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    @staticmethod
    def of(motion: Path | None, names: list[str]) -> "GroundTruth | None":
        if motion is None or not (Path(motion) / "meshes_pkl").is_dir():
            return None
        gt = GroundTruth(Path(motion), names)
        return gt if any(f is not None for f in gt.frames) else None

    def mesh(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(vertices, faces, colours uint8) of motion frame ``i``'s scan."""
        frame = self.frames[i] if 0 <= i < len(self.frames) else None
        if frame is None or not self.take.mesh_file(frame).is_file():
            return None
        if frame not in self._cache:
            from xavatar.data.xhumans import read_scan_pkl

            scan = read_scan_pkl(self.take.mesh_file(frame))
            try:
                colors = self.take.scan_colors(frame, scan)
            except XAvatarError:
                colors = None
            if colors is None:
                colors = np.full((len(scan.vertices), 3), 180, np.uint8)
            self._cache = {frame: (scan.vertices, scan.faces, colors[:, :3])}
        return self._cache[frame]


def frame_params(entry: Entry, frame: int) -> BodyParams:
    """Motion frame ``frame`` of ``entry`` (1 frame), or its body's rest pose without motion."""
    body = entry.model.body
    if entry.motion is None:
        return body.zero_params(1)
    frame = int(np.clip(frame, 0, entry.motion.batch_size - 1))
    p = entry.motion[frame : frame + 1]
    ref = body.skinning_weights
    return p.to(device=ref.device, dtype=ref.dtype) if p.global_orient.dtype != ref.dtype else p


def canonical_params(entry: Entry) -> BodyParams:
    return entry.model.body.canonical_params(1)


def no_grad_body(entry: Entry, params: BodyParams):
    with torch.no_grad():
        return entry.model.body(params)
