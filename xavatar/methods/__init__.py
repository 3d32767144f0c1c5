"""Methods of the comparison, behind one protocol (:mod:`xavatar.methods.base`).

``METHODS`` is the registry that train / animate / evaluate / demo iterate; its order is the
order of the report's columns (baselines first, as in the paper's tables).  To add a method,
write ``xavatar/methods/<name>.py`` defining ``METHOD`` and add it here.
"""

from pathlib import Path

from xavatar.errors import XAvatarError
from xavatar.methods import smplx_d, snarf, xavatar
from xavatar.methods.base import (
    Animatable,
    Method,
    MethodPreset,
    PosedMesh,
    parse_field,
    set_fields,
)
from xavatar.run import RunRecord, read_run_record

METHODS: dict[str, Method] = {m.name: m for m in (smplx_d.METHOD, snarf.METHOD, xavatar.METHOD)}


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise XAvatarError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    return METHODS[name]


def run_label(record: RunRecord) -> str:
    """How reports name a run's method: its display name, or in RGB-D mode its RGB-D one
    (SNARF → PINA)."""
    method = get_method(record.method)
    if record.mode == "rgbd":
        return getattr(method, "rgbd_display_name", method.display_name)
    return method.display_name


def load_run(run: str | Path, device: str = "cpu") -> tuple[Animatable, RunRecord]:
    """Any run folder (of any registered method) → its animatable model and record."""
    record = read_run_record(run)
    return get_method(record.method).load(run, record, device), record


__all__ = [
    "METHODS",
    "Animatable",
    "Method",
    "MethodPreset",
    "PosedMesh",
    "get_method",
    "load_run",
    "run_label",
    "parse_field",
    "set_fields",
]
