"""Training an avatar from posed scans (``xavatar train --mode scan``).

A run directory holds everything ``animate`` needs to rebuild the avatar:

```
RUN/config.json        preset (model + train config), subject, body model, options
RUN/checkpoints/       last.pt (+ step_XXXXXX.pt): model, optimiser, step, RNG state
RUN/log.csv            step, losses, seconds/iteration, points/second
RUN/val.csv            step, held-out occupancy accuracy
```

Multi-GPU: launch with ``torchrun --nproc-per-node K -m xavatar.cli train ...``; each process
trains on its own frames and PyTorch DDP averages the gradients (rank 0 writes the run folder).
"""

import csv
import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from xavatar.body.base import BodyModel
from xavatar.data.xhumans import Subject
from xavatar.errors import XAvatarError
from xavatar.io import require_empty_dir
from xavatar.model.avatar import XAvatar
from xavatar.model.config import Preset, get_preset
from xavatar.train import losses as L
from xavatar.train.data import Frame, load_frames, open_subject_body, sample_batch
from xavatar.train.init import initialise

log = logging.getLogger(__name__)
RUN_FORMAT = "xavatar-run/1"
#: Loss terms, each weighted by TrainConfig.lambda_<term>; log.csv has a column per term.
LOSS_TERMS = ("occ", "bone", "joint", "surface", "normal", "rgb", "tv")


@dataclass
class RunSpec:
    """What a run was trained on; saved as config.json."""

    subject: str
    mode: str
    body: str
    body_model_dir: str | None
    preset: dict
    method: str = "xavatar"
    shape: list | None = None
    gender: str = "neutral"


class TrainStep(nn.Module):
    """Computes the training losses of one batch (a module so that DDP can wrap it)."""

    def __init__(self, avatar: XAvatar, priors: L.BodyPriors, preset: Preset) -> None:
        super().__init__()
        self.avatar, self.priors, self.cfg = avatar, priors, preset.train

    def forward(self, batch, cond: Tensor, tfs: Tensor, step: int) -> dict[str, Tensor]:
        c = self.cfg
        a = self.avatar
        if hasattr(a.deformer.skinning, "clear_cache"):
            a.deformer.skinning.clear_cache()
        out = a.query(batch.points, cond, tfs, batch.labels, differentiable=True)
        terms = {"occ": L.occupancy_loss(out["logits"], batch.occupancy)}
        if c.lambda_bone:
            terms["bone"] = L.bone_occupancy_loss(a, self.priors, cond)
        if c.lambda_joint:
            terms["joint"] = L.joint_skinning_loss(a, self.priors)
        if c.lambda_surface:
            terms["surface"] = L.surface_skinning_loss(a, self.priors)
        if c.lambda_tv and hasattr(a.deformer.skinning, "total_variation"):
            terms["tv"] = a.deformer.skinning.total_variation()
        use_rgb = c.lambda_rgb > 0 and step >= c.rgb_start
        if c.lambda_normal > 0 or use_rgb:
            # surface points: find their canonical correspondences (full init set), then
            # normals (face slice) and colours
            surf = a.query(batch.surface, cond, tfs, None, differentiable=True)
            normals, rgb = a.normals_and_color(surf["xc"], cond, tfs, color=use_rgb,
                                               create_graph=True)  # fmt: skip
            ok = surf["converged"]
            k = batch.normal_count
            if c.lambda_normal > 0 and ok[:, :k].any():
                diff = (normals[:, :k] - batch.surface_normals[:, :k]).pow(2).sum(-1)
                terms["normal"] = diff[ok[:, :k]].mean()
            if use_rgb and ok.any():
                terms["rgb"] = (rgb - batch.surface_colors).abs().sum(-1)[ok].mean()
        terms["total"] = sum(getattr(c, f"lambda_{k}") * v for k, v in terms.items())
        return terms


def _device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise XAvatarError("--device cuda was asked for, but no CUDA GPU is available here")
    if name not in ("cpu", "cuda"):
        raise XAvatarError(f"unknown --device {name!r}; use cpu or cuda")
    return torch.device(name)


def occupancy_accuracy(avatar: XAvatar, frames: list[Frame], points: int, rng, device) -> float:
    """Held-out occupancy accuracy: points near (σ 1 cm) and around each frame's scan, queried
    without part labels (the "full" init set, as at inference)."""
    correct = total = 0
    for f in frames:
        v = np.asarray(f.scan.vertices)
        near = v[rng.integers(0, len(v), points)] + rng.normal(0, 0.01, (points, 3))
        lo, hi = v.min(0) - 0.05, v.max(0) + 0.05
        pts = np.concatenate([near, rng.uniform(lo, hi, (points // 4, 3))]).astype(np.float32)
        gt = f.scan.ray.contains_points(pts)
        x = torch.from_numpy(pts)[None].to(device)
        with torch.no_grad():
            out = avatar.query(x, f.cond[None].to(device), f.tfs[None].to(device), None)
        pred = (out["logits"][0] > 0).cpu().numpy()
        correct += int((pred == gt).sum())
        total += len(gt)
    return correct / total


def _prepare_run_dir(out: Path, resume: bool, force: bool) -> None:
    if resume:
        if not (out / "checkpoints" / "last.pt").exists():
            raise XAvatarError(f"--resume: {out} has no checkpoints/last.pt to resume from")
        return
    require_empty_dir(out, force, "pass --resume to continue it or --force to restart")


def build_body(spec: RunSpec) -> BodyModel:
    """The body model (with the subject's shape) a run was trained with — no subject needed."""
    from xavatar.body import create_body_model

    body_dir = Path(spec.body_model_dir) if spec.body_model_dir else None
    kwargs = {"gender": spec.gender} if spec.body == "smplx" else {}
    shape = torch.tensor(spec.shape) if spec.shape is not None else None
    return create_body_model(spec.body, body_dir, shape=shape, **kwargs)


def build_avatar(spec: RunSpec) -> tuple[XAvatar, BodyModel]:
    """The avatar (untrained) and body model described by a run spec — no subject needed."""
    body = build_body(spec)
    return XAvatar(Preset.from_dict(spec.preset).model, body), body


def method_condition(method: str, body: BodyModel, cond: Tensor) -> Tensor:
    """The fields' condition (..., C) as a method sees it: SNARF is body-pose only (the
    expression part is zeroed), X-Avatar sees body pose and expression."""
    if method != "snarf":
        return cond
    cond = cond.clone()
    cond[..., 3 * body.n_body :] = 0
    return cond


def train(
    data: str | Path,
    out: str | Path,
    mode: str = "scan",
    body: str | None = None,
    body_model_dir: str | Path | None = None,
    preset: str = "quick",
    max_steps: int | None = None,
    device: str = "cpu",
    seed: int = 0,
    resume: bool = False,
    force: bool = False,
    method: str = "xavatar",
    overrides: dict | None = None,
) -> dict:
    """Train an avatar; returns a summary (steps, seconds, s/it, validation accuracy).

    ``method``: "xavatar", or "snarf" — the SNARF baseline through the same pipeline: all-bone
    initialisation, no part-aware sampling, body-only conditioning, and no face or hand skinning
    supervision (no surface skinning loss, no joint targets at finger/jaw/eye joints; its
    skinning starts from the body-only rig, whose hands and face are rigid, and must learn
    fingers and jaw from occupancy alone).
    """
    if method not in ("xavatar", "snarf"):
        raise XAvatarError(f"unknown method {method!r}; use xavatar or snarf")
    if mode != "scan":
        raise XAvatarError(
            "--mode rgbd is not implemented yet (training from RGB-D is a later issue)"
        )
    dev = _device(device)
    out = Path(out)
    data = Path(data)
    _prepare_run_dir(out, resume, force)
    if resume:
        spec = RunSpec(**json.loads((out / "config.json").read_text())["run"])
    else:
        p = get_preset(preset)
        for k, v in (overrides or {}).items():
            target = p.train if hasattr(p.train, k) else p.model
            if not hasattr(target, k):
                raise XAvatarError(f"unknown setting {k!r}")
            setattr(target, k, v)
        if method == "snarf":  # the baseline: no part-aware sampling/init, body-only conditioning
            p.train.part_aware = False
            p.train.lambda_surface = 0.0
        subject = Subject.open(data)
        body_model = open_subject_body(
            subject, body, Path(body_model_dir) if body_model_dir else None
        )
        gender = subject.gender if subject.gender in ("male", "female") else "neutral"
        spec = RunSpec(str(data.resolve()), mode, body_model.name,
                       str(body_model_dir) if body_model_dir else None, p.to_dict(), method,
                       [float(x) for x in subject.shape], gender)  # fmt: skip
    torch.manual_seed(seed)  # network initialisation is part of the seeded run
    avatar, body_model = build_avatar(spec)
    subject = Subject.open(spec.subject)
    preset_obj = Preset.from_dict(spec.preset)
    cfg = preset_obj.train
    # SNARF has no face or hand skinning supervision: body-only skinning start and joint targets
    body_only = spec.method == "snarf"
    steps = max_steps if max_steps is not None else cfg.steps
    if steps < 0:
        raise XAvatarError("--max-steps must be ≥ 0")

    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1 or torch.distributed.is_initialized()
    rank = int(os.environ.get("RANK", "0"))
    torch.manual_seed(seed + rank)
    rng = np.random.default_rng(seed + rank)
    log.info("loading %s frames of %s", "train", subject.root)
    frames = load_frames(subject, "train", body_model)
    val_frames = (
        load_frames(subject, "test", body_model, every=4) if "test" in subject.takes else []
    )
    for f in frames + val_frames:
        f.cond = method_condition(spec.method, body_model, f.cond)

    out.mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(exist_ok=True)
    start_step = 0
    init_info = {"cached": True, "seconds": 0.0}
    opt_state = None
    if resume:
        ckpt = torch.load(out / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)
        avatar.load_state_dict(ckpt["model"])
        opt_state = ckpt["optimizer"]
        start_step = ckpt["step"]
        rng = np.random.default_rng(seed + rank + start_step)
        torch.set_rng_state(ckpt["torch_rng"])
    else:
        init_info = initialise(
            avatar, body_model, cfg.init_steps, seed, body_only_skinning=body_only
        )
        log.info("initialisation: %s (%.1f s)", "cached" if init_info["cached"] else "pre-trained",
                 init_info["seconds"])  # fmt: skip
        (out / "config.json").write_text(
            json.dumps({"format": RUN_FORMAT, "run": asdict(spec)}, indent=1)
        )
    avatar.to(dev)
    priors = L.BodyPriors(body_model, body_only=body_only).to(dev)
    step_module: nn.Module = TrainStep(avatar, priors, preset_obj)
    if distributed:
        if not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        step_module = nn.parallel.DistributedDataParallel(step_module, find_unused_parameters=True)
    opt = torch.optim.Adam(avatar.parameters(), lr=cfg.lr)
    if opt_state is not None:
        opt.load_state_dict(opt_state)
    log_path, val_path = out / "log.csv", out / "val.csv"
    new_log = not log_path.exists() or not resume
    log_file = open(log_path, "w" if new_log else "a", newline="")
    writer = csv.writer(log_file)
    if new_log:
        writer.writerow(["step", "total", *LOSS_TERMS, "s_per_it", "points_per_s"])
    val_log = open(val_path, "w" if new_log else "a", newline="")
    val_writer = csv.writer(val_log)
    if new_log:
        val_writer.writerow(["step", "occupancy_accuracy"])
    is_main = rank == 0
    val_rng = np.random.default_rng(1234)
    history = []
    t_start = time.perf_counter()
    bar = tqdm(range(start_step, steps), desc="train", unit="it", disable=None if is_main else True,
               initial=start_step, total=steps)  # fmt: skip
    val_acc = None
    if is_main and val_frames and start_step == 0:
        val_acc = occupancy_accuracy(avatar, val_frames, cfg.val_points, val_rng, dev)
        val_writer.writerow([0, f"{val_acc:.5f}"])
        log.info("held-out occupancy accuracy at step 0: %.4f", val_acc)
    first_loss = None
    for step in bar:
        t0 = time.perf_counter()
        pick = rng.choice(
            len(frames), cfg.frames_per_batch, replace=len(frames) < cfg.frames_per_batch
        )
        fs = [frames[i] for i in pick]
        batch = sample_batch(fs, cfg.points_per_frame, cfg.sigma, rng, cfg.part_aware,
                             cfg.normal_points, cfg.color_points, cfg.uniform_fraction,
                             cfg.uniform_pad)  # fmt: skip
        batch = _to(batch, dev)
        cond = torch.stack([f.cond for f in fs]).to(dev)
        tfs = torch.stack([f.tfs for f in fs]).to(dev)
        if cfg.warmup_steps:
            for group in opt.param_groups:
                group["lr"] = cfg.lr * min(1.0, (step + 1) / cfg.warmup_steps)
        terms = step_module(batch, cond, tfs, step)
        opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(avatar.parameters(), cfg.grad_clip)
        opt.step()
        dt = time.perf_counter() - t0
        values = {k: float(v.detach()) for k, v in terms.items()}
        history.append((values["total"], dt))
        first_loss = values["total"] if first_loss is None else first_loss
        n_points = batch.points.shape[0] * batch.points.shape[1]
        if is_main and (step % cfg.log_every == 0 or step == steps - 1):
            writer.writerow([step] + [f"{values.get(k, float('nan')):.6f}" for k in
                            ("total", *LOSS_TERMS)]
                            + [f"{dt:.4f}", f"{n_points / dt:.1f}"])  # fmt: skip
            log_file.flush()
            bar.set_postfix(loss=f"{values['total']:.4f}", s_it=f"{dt:.2f}")
        done = step + 1
        if is_main and (done % cfg.checkpoint_every == 0 or done == steps):
            _save(out, avatar, opt, done)
        if is_main and val_frames and (done % cfg.val_every == 0 or done == steps):
            val_acc = occupancy_accuracy(avatar, val_frames, cfg.val_points, val_rng, dev)
            val_writer.writerow([done, f"{val_acc:.5f}"])
            val_log.flush()
            log.info("step %d: held-out occupancy accuracy %.4f", done, val_acc)
    bar.close()
    log_file.close()
    val_log.close()
    if is_main and steps == start_step and not (out / "checkpoints" / "last.pt").exists():
        _save(out, avatar, opt, start_step)
    seconds = time.perf_counter() - t_start
    its = [dt for _, dt in history]
    return {"steps": steps, "start_step": start_step, "seconds": seconds,
            "s_per_it": float(np.median(its)) if its else None,
            "first_loss": first_loss, "last_loss": history[-1][0] if history else None,
            "val_accuracy": val_acc, "init": init_info}  # fmt: skip


def _to(batch, dev):
    for k in ("points", "occupancy", "surface", "surface_colors", "surface_normals"):
        setattr(batch, k, getattr(batch, k).to(dev))
    if batch.labels is not None:
        batch.labels = batch.labels.to(dev)
    return batch


def _save(out: Path, avatar: XAvatar, opt, step: int) -> None:
    state = {"model": avatar.state_dict(), "optimizer": opt.state_dict(), "step": step,
             "torch_rng": torch.get_rng_state()}  # fmt: skip
    tmp = out / "checkpoints" / "last.tmp"
    torch.save(state, tmp)
    tmp.replace(out / "checkpoints" / "last.pt")


def read_run_spec(run: str | Path) -> RunSpec:
    """The RunSpec of a run folder (any method), with a clear error for anything else."""
    cfg_path = Path(run) / "config.json"
    if not cfg_path.exists():
        raise XAvatarError(f"{run} is not a training run (no config.json)")
    try:
        meta = json.loads(cfg_path.read_text())
    except (OSError, ValueError) as exc:
        raise XAvatarError(f"{cfg_path} is not readable JSON ({exc})") from exc
    if meta.get("format") != RUN_FORMAT:
        raise XAvatarError(f"{cfg_path}: unknown run format {meta.get('format')!r}")
    try:
        return RunSpec(**meta["run"])
    except (KeyError, TypeError) as exc:
        raise XAvatarError(f"{cfg_path}: not a valid run description ({exc})") from exc


def load_run(run: str | Path, device: str = "cpu") -> tuple[XAvatar, BodyModel, RunSpec, int]:
    """Rebuild a trained (X-Avatar or SNARF) avatar from its run folder alone."""
    run = Path(run)
    spec = read_run_spec(run)
    if spec.method not in ("xavatar", "snarf"):
        raise XAvatarError(f"{run} is a {spec.method} run, not a neural avatar")
    if not (run / "checkpoints" / "last.pt").exists():
        raise XAvatarError(f"{run} is not a training run (no checkpoints/last.pt)")
    avatar, body = build_avatar(spec)
    ckpt = torch.load(run / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)
    avatar.load_state_dict(ckpt["model"])
    return avatar.to(_device(device)).eval(), body, spec, ckpt["step"]
