"""The neural avatar methods: one trainer (:mod:`xavatar.train.trainer`), configured.

X-Avatar (:mod:`xavatar.methods.xavatar`) and SNARF (:mod:`xavatar.methods.snarf`) are both a
:class:`NeuralMethod`; they differ only in their presets (init set, part-aware sampling,
condition, rig, losses).  Each has scan presets (an occupancy field) and RGB-D presets of the
same names (an SDF; seed §2.6): ``--mode`` picks the set, ``--preset`` the member.  SNARF in
RGB-D mode is the PINA baseline of seed Tab. 9.
"""

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import torch
import tyro

from xavatar.body.base import BodyModel, BodyParams
from xavatar.errors import XAvatarError
from xavatar.methods.base import MethodPreset, PosedMesh, copy_config, pick_preset
from xavatar.model.avatar import XAvatar
from xavatar.model.extract import SurfaceTracker, posed_mesh
from xavatar.run import RunRecord, build_body, load_checkpoint
from xavatar.train.config import NeuralConfig
from xavatar.train.trainer import fit_neural
from xavatar.validate import check_device


@dataclass
class NeuralFitArgs:
    """Fit a neural avatar to a subject's posed scans (X-Humans layout)."""

    data: Path | None
    """Subject folder (train/ and test/ takes); may be left out with --resume."""
    out: Path
    """Run folder (must be empty unless --resume or --force)."""
    config: Annotated[NeuralConfig, tyro.conf.arg(name="")] = field(default_factory=NeuralConfig)
    preset: Literal["quick", "paper"] = "quick"
    """quick (2-core CPU, minutes) or paper (the published sizes, GPU); sets the defaults of
    every --model.* and --train.* option below."""
    mode: Literal["scan", "rgbd"] = "scan"
    """scan (an occupancy field from textured scans) or rgbd (an SDF from the colour + depth
    renders in render/, one view per frame; seed §2.6); picks the preset set, so the defaults
    below are those of --mode's --preset."""
    body: Literal["anny", "smplx"] | None = None
    """Body model; default: the one the subject is registered with."""
    body_model_dir: Path | None = None
    """Folder with SMPLX_<GENDER>.npz (smplx subjects)."""
    max_steps: int | None = None
    """Stop after this many steps (default: --train.steps)."""
    device: Literal["cpu", "cuda"] = "cpu"
    seed: int | None = None
    """Random seed of sampling and initialisation (default 0; a resumed run keeps its own)."""
    resume: bool = False
    """Continue the run in OUT from its last checkpoint, exactly (its settings are the
    defaults; changing one is refused)."""
    force: bool = False
    """Restart into a non-empty OUT."""


class NeuralAnimatable:
    """A trained neural avatar: marching cubes + skinning per frame (:func:`posed_mesh`)."""

    def __init__(self, avatar: XAvatar, body: BodyModel, step: int) -> None:
        self.avatar, self.body, self.step = avatar, body, step

    def posed_meshes(
        self, params: BodyParams, resolution: int, mode: str
    ) -> Callable[[int], PosedMesh]:
        with torch.no_grad():
            posed = self.body(params)
            cond = self.body.condition(params)

        # one tracker per sequence: frames are meshed in order (animate, viewer timelines)
        tracker = SurfaceTracker(self.avatar, resolution) if mode == "track" else None

        def frame(i: int) -> PosedMesh:
            tfs = posed.bone_transforms[i : i + 1]
            mesh = posed_mesh(self.avatar, cond[i : i + 1], tfs, resolution, mode,
                              posed.vertices[i], tracker=tracker)  # fmt: skip
            return PosedMesh(*mesh)

        return frame


class NeuralMethod:
    """A :class:`~xavatar.methods.base.Method` backed by the neural trainer."""

    fit_args = NeuralFitArgs

    def __init__(
        self,
        name: str,
        display_name: str,
        description: str,
        presets: dict[str, MethodPreset],
        rgbd_presets: dict[str, MethodPreset],
        default_preset: str = "quick",
        rgbd_display_name: str | None = None,
    ) -> None:
        """``presets`` / ``rgbd_presets``: the scan and RGB-D configurations, same names;
        ``rgbd_display_name``: how reports name the method in RGB-D mode (default: the same)."""
        self.name, self.display_name, self.description = name, display_name, description
        self.presets, self.rgbd_presets, self.default_preset = presets, rgbd_presets, default_preset
        self.rgbd_display_name = rgbd_display_name or display_name

    def config(self, preset: str | None = None, mode: str = "scan") -> NeuralConfig:
        presets = self.rgbd_presets if mode == "rgbd" else self.presets
        return copy_config(pick_preset(self.name, presets, preset or self.default_preset).config)

    def config_from_dict(self, d: dict) -> NeuralConfig:
        return NeuralConfig.from_dict(d)

    def fit(self, data, out, config: NeuralConfig | None, **options) -> dict:
        return fit_neural(data, out, config, self.name, **options)

    def default_args(self, preset: str | None = None, mode: str = "scan") -> NeuralFitArgs:
        preset = preset or self.default_preset
        return NeuralFitArgs(data=None, out=tyro.MISSING, config=self.config(preset, mode),
                             preset=preset, mode=mode)  # fmt: skip

    def describe(self, s: dict) -> str:
        if s.get("val_surface_mm") is not None:
            acc = f"{s['val_surface_mm']:.2f} mm mean |SDF| of the test depth points"
        else:
            acc = f"{s['val_accuracy']:.4f}" if s["val_accuracy"] is not None else "n/a"
        poses = s.get("pose_offsets")
        refined = (
            f", refined poses (joint offsets mean {poses['mean_deg']:.2f}°, max "
            f"{poses['max_deg']:.2f}°) in {poses['refined_params']}"
            if poses
            else ""
        )
        return (
            f"{s['steps']} steps, {s['seconds']:.1f} s, median {s['s_per_it'] or 0:.2f} s/it, "
            f"loss {s['first_loss'] or 0:.4f} → {s['last_loss'] or 0:.4f}, "
            f"held-out accuracy {acc}{refined}"
        )

    def load(self, run, record: RunRecord, device: str = "cpu") -> NeuralAnimatable:
        body = build_body(record.body)
        avatar = XAvatar(NeuralConfig.from_dict(record.config).model, body)
        ckpt = load_checkpoint(run)
        try:
            avatar.load_state_dict(ckpt["model"])
        except (KeyError, RuntimeError) as exc:
            raise XAvatarError(
                f"{Path(run)}: the checkpoint does not match its config.json ({type(exc).__name__})"
            ) from exc
        return NeuralAnimatable(avatar.to(check_device(device)).eval(), body, int(ckpt["step"]))
