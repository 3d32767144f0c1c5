"""The body model a subject is registered with, shaped like the subject."""

from pathlib import Path

import torch

from xavatar.body import create_body_model
from xavatar.body.base import BodyModel
from xavatar.data.xhumans import Subject
from xavatar.errors import DataError


def open_subject_body(subject: Subject, body: str | None, body_model_dir: Path | None) -> BodyModel:
    """The body model of a subject, with the subject's shape (and gender for SMPL-X)."""
    name = body or subject.body_model
    if name != subject.body_model:
        raise DataError(f"{subject.root} is registered with {subject.body_model}, not {name}")
    gender = subject.gender if subject.gender in ("male", "female") else "neutral"
    kwargs = {"gender": gender} if name == "smplx" else {}
    return create_body_model(name, body_model_dir, shape=torch.as_tensor(subject.shape), **kwargs)
