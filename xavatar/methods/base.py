"""The method protocol: what every method of the comparison (X-Avatar, SNARF, SMPLX+D, …)
provides, so that train / animate / evaluate / demo treat them alike.

A method

* has a typed config dataclass with named presets (the single source of its settings; the
  command line is generated from it, and the resolved config lands in ``config.json``);
* **fits** a subject into a run folder (:mod:`xavatar.run`);
* **loads** a run folder into an :class:`Animatable`, which turns body parameters into meshes.

Adding a method = one new module defining a :class:`Method` plus one line in
:data:`xavatar.methods.METHODS`.
"""

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

from xavatar.body.base import BodyModel, BodyParams
from xavatar.errors import XAvatarError
from xavatar.run import RunRecord


class PosedMesh(NamedTuple):
    """One frame's output: vertices (V, 3) float, faces (F, 3) int, colours (V, 3) uint8."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray


class Animatable(Protocol):
    """A fitted method, ready to pose."""

    body: BodyModel
    """The body model (with the subject's shape) the run was fitted with."""

    def posed_meshes(
        self, params: BodyParams, resolution: int, mode: str
    ) -> Callable[[int], PosedMesh]:
        """Frame i of ``params`` (B frames) → its mesh in the motion's world frame.
        ``resolution`` / ``mode`` ("fast" or "exact") apply to implicit surfaces only."""
        ...


@dataclass(frozen=True)
class MethodPreset:
    """A named, described configuration of a method."""

    description: str
    config: Any


class Method(Protocol):
    name: str
    """Registry key and run-folder ``method`` (e.g. "xavatar", "smplx-d")."""
    display_name: str
    """How reports name it (e.g. "X-Avatar", "SMPLX+D")."""
    description: str
    presets: dict[str, MethodPreset]
    default_preset: str
    fit_args: type
    """The dataclass the command line is generated from: ``data``, ``out``, ``config``,
    ``preset`` and options that ``fit`` takes as keywords (see :func:`fit_with_args`)."""

    def config(self, preset: str | None = None) -> Any:
        """A fresh copy of a preset's config."""
        ...

    def config_from_dict(self, d: dict) -> Any:
        """Inverse of ``dataclasses.asdict`` on this method's config."""
        ...

    def fit(self, data: str | Path, out: str | Path, config: Any, **options: Any) -> dict:
        """Fit a subject into the run folder ``out``; returns a summary with ``seconds``."""
        ...

    def default_args(self, preset: str | None = None) -> Any:
        """A ``fit_args`` instance holding ``preset``'s config (required paths missing)."""
        ...

    def describe(self, summary: dict) -> str:
        """One line on a ``fit`` summary (for the command line)."""
        ...

    def load(self, run: str | Path, record: RunRecord, device: str = "cpu") -> Animatable:
        """Rebuild the fitted method from its run folder alone."""
        ...


def fit_with_args(method: Method, args: Any) -> dict:
    """``method.fit`` with a parsed ``method.fit_args`` instance: every field other than the
    subject, run folder, config and preset name is passed on as a keyword option."""
    skip = {"data", "out", "config", "preset"}
    options = {
        f.name: getattr(args, f.name) for f in dataclasses.fields(args) if f.name not in skip
    }
    return method.fit(args.data, args.out, args.config, **options)


def copy_config(config: Any) -> Any:
    """A deep copy of a (nested) config dataclass."""
    changes = {
        f.name: copy_config(getattr(config, f.name))
        for f in dataclasses.fields(config)
        if dataclasses.is_dataclass(getattr(config, f.name))
    }
    return dataclasses.replace(config, **changes)


def pick_preset(method_name: str, presets: dict[str, MethodPreset], name: str) -> MethodPreset:
    if name not in presets:
        raise XAvatarError(
            f"unknown preset {name!r} for {method_name}; choose from {', '.join(presets)}"
        )
    return presets[name]


def set_fields(config: Any, overrides: dict[str, Any], strict: bool = True) -> list[str]:
    """Set dotted fields (``"train.lambda_tv": 0.1``) of a nested config dataclass in place.

    Returns the names that were set; a name the config does not have is an error, or with
    ``strict=False`` is left out (e.g. one override list for several methods)."""
    done = []
    for name, value in overrides.items():
        *path, leaf = name.split(".")
        target = config
        for part in path:
            target = getattr(target, part, None)
        if target is None or not dataclasses.is_dataclass(target) or not hasattr(target, leaf):
            if strict:
                raise XAvatarError(f"unknown setting {name!r}")
            continue
        setattr(target, leaf, value)
        done.append(name)
    return done


def parse_field(text: str) -> tuple[str, Any]:
    """``"train.lr=2.5e-4"`` → ("train.lr", 2.5e-4): the value parsed as JSON where it
    parses, else kept as the string (the ``KEY=VALUE`` form of :func:`set_fields`)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise XAvatarError(f"{text!r}: expected KEY=VALUE")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value
