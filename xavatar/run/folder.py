"""One module owns the run folder that every method writes and ``animate`` reads::

    RUN/config.json            format, method, its fully resolved config, seed, subject, mode,
                               body model (name, model folder, subject shape, gender), version
    RUN/checkpoints/last.pt    model, optimiser, step, torch and numpy RNG states (neural methods)
    RUN/...                    method-specific files (e.g. SMPLX+D's displacements.npz)

Loading never runs code from the folder: config.json is JSON, and checkpoints hold only tensors
and plain containers, read with ``torch.load(weights_only=True)`` (the numpy RNG state is kept
as a JSON string for that reason).
"""

import json
import os
import pickle
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from xavatar.body.base import BodyModel
from xavatar.errors import XAvatarError
from xavatar.io import check_writable_dir, require_empty_dir

RUN_FORMAT = "xavatar-run/2"
CONFIG_FILE = "config.json"
CHECKPOINT = Path("checkpoints") / "last.pt"


@dataclass
class BodySpec:
    """The body model a run was fitted with — enough to rebuild it without the subject."""

    name: str
    """"anny" or "smplx"."""
    model_dir: str | None = None
    """Folder of the SMPL-X model files (None for Anny)."""
    shape: list[float] | None = None
    """The subject's shape coefficients (None: the model's default shape)."""
    gender: str = "neutral"


@dataclass
class RunRecord:
    """What ``config.json`` holds."""

    method: str
    """Registered method name (``xavatar.methods.METHODS``)."""
    config: dict
    """The method's resolved config (``dataclasses.asdict``), as fitted."""
    subject: str
    """Absolute path of the subject folder it was fitted on."""
    body: BodySpec
    mode: str = "scan"
    seed: int = 0
    version: str = ""
    """xavatar version that wrote the run."""
    format: str = RUN_FORMAT
    extra: dict = field(default_factory=dict)
    """Method-specific facts (e.g. the initialisation cache key)."""


def write_run_record(run: str | Path, record: RunRecord) -> Path:
    """Write ``RUN/config.json`` atomically; returns its path."""
    import xavatar

    record.version = record.version or xavatar.__version__
    path = Path(run) / CONFIG_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(asdict(record), indent=1))
    os.replace(tmp, path)
    return path


def read_run_record(run: str | Path) -> RunRecord:
    """The record of a run folder (any method), with a one-line error for anything else."""
    path = Path(run) / CONFIG_FILE
    if not path.is_file():
        raise XAvatarError(f"{run} is not a run folder (no {CONFIG_FILE})")
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise XAvatarError(f"{path} is not readable JSON ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != RUN_FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise XAvatarError(
            f"{path}: unknown run format {found!r} (this xavatar reads {RUN_FORMAT})"
        )
    try:
        body = BodySpec(**meta.pop("body"))
        return RunRecord(body=body, **meta)
    except (KeyError, TypeError) as exc:
        raise XAvatarError(f"{path}: not a valid run description ({exc})") from exc


def build_body(spec: BodySpec) -> BodyModel:
    """The body model (with the subject's shape) a run was fitted with — no subject needed."""
    from xavatar.body import create_body_model

    body_dir = Path(spec.model_dir) if spec.model_dir else None
    kwargs = {"gender": spec.gender} if spec.name == "smplx" else {}
    shape = torch.tensor(spec.shape) if spec.shape is not None else None
    return create_body_model(spec.name, body_dir, shape=shape, **kwargs)


def prepare_run_dir(out: str | Path, resume: bool = False, force: bool = False) -> Path:
    """Check that ``out`` may receive a new run (empty, or ``force``) or holds one to resume."""
    out = Path(out)
    if resume:
        if not (out / CHECKPOINT).exists():
            raise XAvatarError(f"--resume: {out} has no {CHECKPOINT.as_posix()} to resume from")
        return out
    require_empty_dir(out, force, "pass --resume to continue it or --force to restart")
    existed = out.exists()
    check_writable_dir(out, "--out")  # before any frame is loaded
    if not existed:
        out.rmdir()  # created by the check; the run creates it again once it starts
    return out


def save_checkpoint(run: str | Path, state: dict, keep_as: str | None = None) -> Path:
    """Write ``state`` (tensors and plain containers only) to ``RUN/checkpoints/last.pt``
    atomically (a crash mid-write leaves the previous checkpoint); ``keep_as`` also keeps a
    copy under that name (e.g. ``step_000100.pt``)."""
    folder = Path(run) / CHECKPOINT.parent
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / "last.pt.tmp"
    torch.save(state, tmp)
    if keep_as:
        torch.save(state, folder / keep_as)
    os.replace(tmp, folder / CHECKPOINT.name)
    return folder / CHECKPOINT.name


def load_checkpoint(run: str | Path, name: str = CHECKPOINT.name) -> dict:
    """The checkpoint ``RUN/checkpoints/<name>``, loaded on the CPU with ``weights_only=True``
    (no code runs; a file naming any other global is refused with a one-line error)."""
    path = Path(run) / CHECKPOINT.parent / name
    if not path.is_file():
        raise XAvatarError(f"{run} has no checkpoint {path.relative_to(run).as_posix()}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:  # weights_only refused a global
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise XAvatarError(
            f"{path} holds objects a checkpoint may not contain (refused for safety: {first})"
        ) from exc
    except (RuntimeError, EOFError, OSError, ValueError) as exc:
        raise XAvatarError(
            f"{path} is not a readable checkpoint (truncated or corrupt: {type(exc).__name__})"
        ) from exc
    if not isinstance(state, dict):
        raise XAvatarError(f"{path} is not an xavatar checkpoint")
    return state
