"""The SMPLX+D baseline of X-Avatar (seed §4): the body model plus one mean rest-space offset
per vertex, fitted to the train scans (seconds); the model itself is
:class:`xavatar.model.displaced.DisplacedBody`.

Fitting: per training frame every posed registration vertex is matched to its closest point on
the scan surface; the offset is rotated back to rest space with the vertex's blended rotation
and averaged over frames (offsets longer than ``max_offset`` — a vertex whose closest scan
point belongs to another limb — are left out of that frame's mean).  Vertex colours: mean of
the atlas-baked scan colour at the closest scan vertex.  Run folder::

    RUN/config.json        method "smplx-d", its config, the body model
    RUN/displacements.npz  offsets (V, 3), colors (V, 3), frames (V,) frames averaged
"""

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro

from xavatar.body.base import BodyParams
from xavatar.data.subject_body import open_subject_body
from xavatar.data.xhumans import Subject
from xavatar.errors import XAvatarError
from xavatar.io import require_empty_dir
from xavatar.methods.base import MethodPreset, PosedMesh, copy_config, pick_preset
from xavatar.model.displaced import DisplacedBody
from xavatar.run import BodySpec, RunRecord, build_body, write_run_record
from xavatar.train.displacements import fit_displacements

log = logging.getLogger(__name__)
DISPLACEMENTS_FILE = "displacements.npz"


@dataclass
class SmplxDConfig:
    max_offset: float = 0.1
    """Offsets longer than this (m) are left out of a frame's mean (another limb's surface)."""
    every: int = 1
    """Use every n-th training frame."""


@dataclass
class SmplxDFitArgs:
    """Fit SMPLX+D: the body model plus one mean rest-space offset per vertex (seconds)."""

    data: Path
    """Subject folder (train/ and test/ takes)."""
    out: Path
    """Run folder (must be empty unless --force)."""
    config: Annotated[SmplxDConfig, tyro.conf.arg(name="")] = field(default_factory=SmplxDConfig)
    preset: Literal["default"] = "default"
    """The only preset: default."""
    body: Literal["anny", "smplx"] | None = None
    """Body model; default: the one the subject is registered with."""
    body_model_dir: Path | None = None
    """Folder with SMPLX_<GENDER>.npz (smplx subjects)."""
    force: bool = False
    """Overwrite a non-empty OUT."""


class DisplacedAnimatable:
    """An SMPLX+D run: the displaced body mesh per frame (resolution and mode do not apply)."""

    def __init__(self, model: DisplacedBody) -> None:
        self.model, self.body = model, model.body

    def posed_meshes(
        self, params: BodyParams, resolution: int, mode: str
    ) -> Callable[[int], PosedMesh]:
        faces = self.model.faces.numpy()
        colors = (np.clip(self.model.colors.numpy(), 0, 1) * 255).astype(np.uint8)

        def frame(i: int) -> PosedMesh:
            with torch.no_grad():
                v = self.model(params[i : i + 1])[0].numpy()
            return PosedMesh(v, faces, colors)

        return frame


class SmplxDMethod:
    name = "smplx-d"
    display_name = "SMPLX+D"
    description = "SMPLX+D baseline: the body model plus one mean rest-space offset per vertex"
    presets = {"default": MethodPreset("mean offsets of all train frames", SmplxDConfig())}
    default_preset = "default"
    fit_args = SmplxDFitArgs

    def config(self, preset: str | None = None) -> SmplxDConfig:
        return copy_config(pick_preset(self.name, self.presets, preset or "default").config)

    def config_from_dict(self, d: dict) -> SmplxDConfig:
        return SmplxDConfig(**d)

    def default_args(self, preset: str | None = None) -> SmplxDFitArgs:
        return SmplxDFitArgs(tyro.MISSING, tyro.MISSING, self.config(preset))

    def fit(
        self,
        data,
        out,
        config: SmplxDConfig | None = None,
        *,
        body: str | None = None,
        body_model_dir=None,
        force: bool = False,
    ) -> dict:
        """Fit on a subject's train scans and write a run folder ``xavatar animate`` reads."""
        config = config or SmplxDConfig()
        if config.every < 1:
            raise XAvatarError("--every must be ≥ 1")
        if not config.max_offset > 0:  # also refuses NaN
            raise XAvatarError(f"--max-offset must be > 0 (metres), not {config.max_offset}")
        out, data = Path(out), Path(data)
        require_empty_dir(out, force, "pass --force to overwrite it")
        t0 = time.perf_counter()
        subject = Subject.open(data)
        body_dir = Path(body_model_dir) if body_model_dir else None
        body_model = open_subject_body(subject, body, body_dir)
        offsets, colors, count, _ = fit_displacements(
            subject, body_model, max_offset=config.max_offset, every=config.every
        )
        gender = subject.gender if subject.gender in ("male", "female") else "neutral"
        record = RunRecord(
            method=self.name,
            config=asdict(config),
            subject=str(data.resolve()),
            body=BodySpec(
                body_model.name,
                str(body_dir) if body_dir else None,
                [float(x) for x in subject.shape],
                gender,
            ),
        )
        out.mkdir(parents=True, exist_ok=True)
        np.savez(out / DISPLACEMENTS_FILE, offsets=offsets, colors=colors, frames=count)
        write_run_record(out, record)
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

    def describe(self, s: dict) -> str:
        return f"fitted in {s['seconds']:.1f} s, mean offset {s['mean_offset_mm']:.1f} mm"

    def load(self, run, record: RunRecord, device: str = "cpu") -> DisplacedAnimatable:
        path = Path(run) / DISPLACEMENTS_FILE
        if not path.exists():
            raise XAvatarError(f"{run}: an smplx-d run without {DISPLACEMENTS_FILE}")
        try:
            with np.load(path, allow_pickle=False) as z:
                offsets, colors = torch.from_numpy(z["offsets"]), torch.from_numpy(z["colors"])
        except (OSError, ValueError, KeyError) as exc:
            raise XAvatarError(f"{path} is not a readable displacements file ({exc})") from exc
        body = build_body(record.body)
        if offsets.shape != (body.num_vertices, 3) or colors.shape != offsets.shape:
            raise XAvatarError(
                f"{path}: offsets {tuple(offsets.shape)} do not fit a body model with "
                f"{body.num_vertices} vertices"
            )
        return DisplacedAnimatable(DisplacedBody(body, offsets, colors))


METHOD = SmplxDMethod()
