"""Fitting a neural avatar (X-Avatar, and SNARF as a configuration of it) from posed scans
(``mode="scan"``: an occupancy field) or RGB-D point clouds (``mode="rgbd"``: an SDF, seed §2.6).

The run folder (:mod:`xavatar.run`) holds ``config.json`` and ``checkpoints/last.pt``; this
module adds::

    RUN/log.csv            step, losses, seconds/iteration, points/second
    RUN/val.csv            step, held-out occupancy accuracy (scan) or held-out mean |SDF| of
                           the test takes' depth points in mm (rgbd)
    RUN/tensorboard/       the same scalars, when the ``tensorboard`` package is installed
    RUN/refined_params/    with ``train.optimize_poses``: the refined train-frame parameters
                           (:mod:`xavatar.train.poses`), rewritten with every checkpoint

Multi-GPU: launch with ``torchrun --nproc-per-node K -m xavatar.cli train ...``; each process
samples its own frames and PyTorch DDP averages the gradients.  Only rank 0 touches the run
folder (checks, config, logs, checkpoints).
"""

import csv
import json
import logging
import math
import os
import time
from contextlib import contextmanager
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from xavatar.body.base import BodyModel, BodyParams
from xavatar.body.parts import PartLabel
from xavatar.data.subject_body import open_subject_body
from xavatar.data.xhumans import Subject
from xavatar.errors import XAvatarError
from xavatar.model.avatar import XAvatar, build_prior, sdf_from_score
from xavatar.model.skinning import VoxelSkinningField
from xavatar.progress import Progress
from xavatar.run import (
    BodySpec,
    RunRecord,
    build_body,
    load_checkpoint,
    prepare_run_dir,
    read_run_record,
    save_checkpoint,
    write_run_record,
)
from xavatar.train import losses as L
from xavatar.train.config import NeuralConfig, TrainConfig
from xavatar.train.data import (
    CloudBatch,
    CloudFrame,
    Frame,
    PointBatch,
    load_cloud_frames,
    load_frames,
    sample_batch,
    sample_cloud_batch,
)
from xavatar.train.displacements import (
    canonical_displaced_vertices,
    canonical_scans,
    fit_displacements,
    fused_depth_surface,
    smooth_on_mesh,
    spread_frames,
)
from xavatar.train.init import initialise
from xavatar.train.poses import REFINED_DIR, PoseOffsets, write_refined_params
from xavatar.train.rig import make_rig
from xavatar.validate import check_device

log = logging.getLogger(__name__)
#: Loss terms, each weighted by TrainConfig.lambda_<term>; log.csv has a column per term.
LOSS_TERMS = ("occ", "bone", "joint", "surface", "normal", "level", "rgb", "tv", "pose_prior",
              "sdf", "eikonal", "free")  # fmt: skip
#: What val.csv measures per mode (column name).
VAL_METRIC = {"scan": "occupancy_accuracy", "rgbd": "surface_error_mm"}


class TrainStep(nn.Module):
    """Computes the training losses of one batch (a module so that DDP can wrap it)."""

    def __init__(self, avatar: XAvatar, priors: L.BodyPriors, cfg: TrainConfig) -> None:
        super().__init__()
        self.avatar, self.priors, self.cfg = avatar, priors, cfg

    def forward(
        self, batch: PointBatch | CloudBatch, cond: Tensor, tfs: Tensor, step: int
    ) -> dict[str, Tensor]:
        a = self.avatar
        if hasattr(a.deformer.skinning, "clear_cache"):
            a.deformer.skinning.clear_cache()
            # the step's voxel weights, once with their graph: the no-grad search reuses them
            a.deformer.skinning.voxel_weights()
        terms = self._skinning_terms()
        if isinstance(batch, CloudBatch):
            terms.update(self._cloud_terms(batch, cond, tfs, step))
        else:
            terms.update(self._scan_terms(batch, cond, tfs, step))
        terms["total"] = sum(getattr(self.cfg, f"lambda_{k}") * v for k, v in terms.items())
        return terms

    def _starts(self, points: Tensor, anchors: Tensor | None, tfs: Tensor,
                use: bool | None = None) -> Tensor | None:  # fmt: skip
        """Search starts (B, N, 3) of ``points`` (B, N, 3) from their nearest registration
        vertices ``anchors`` (B, N) if ``use`` (default TrainConfig.registration_starts),
        else None."""
        use = self.cfg.registration_starts if use is None else use
        if not use or anchors is None:
            return None
        weights = self.priors.vertex_weights[anchors]
        return self.avatar.deformer.starts_from_weights(points, tfs.detach(), weights)

    def _skinning_terms(self) -> dict[str, Tensor]:
        c, a, terms = self.cfg, self.avatar, {}
        if c.lambda_joint:
            terms["joint"] = L.joint_skinning_loss(a, self.priors)
        if c.lambda_surface:
            terms["surface"] = L.surface_skinning_loss(a, self.priors)
        if c.lambda_tv and hasattr(a.deformer.skinning, "total_variation"):
            terms["tv"] = a.deformer.skinning.total_variation()
        return terms

    def _cloud_terms(self, batch: CloudBatch, cond: Tensor, tfs: Tensor, step: int):
        """RGB-D (seed §2.6): L1 on the SDF of the observed points (min-pooled candidates,
        with implicit-differentiation gradients, so the skinning learns from the surface too),
        normals (L2 norm of the difference, as X-Avatar's RGB-D loss) and colours on a subset,
        eikonal on canonical samples around the body; no bone occupancy term."""
        c, a = self.cfg, self.avatar
        points, labels, n = batch.points, batch.labels, batch.points.shape[1]
        if batch.free is not None:  # one search for both sets; free points in the body group
            points = torch.cat([points, batch.free], dim=1)
            if labels is not None:
                body = torch.full((batch.free.shape[1],), int(PartLabel.BODY), device=labels.device)
                labels = torch.cat([labels, body.to(labels.dtype)])
        starts = self._starts(batch.points, batch.anchors, tfs)
        if starts is not None and batch.free is not None:  # free points: no anchor
            starts = torch.cat([starts, torch.full_like(batch.free, float("nan"))], dim=1)
        out = a.query(points, cond, tfs, labels, differentiable=True, starts=starts)
        sdf = sdf_from_score(out["logits"])
        ok = out["converged"][:, :n] & (batch.weights > 0)
        terms = {"sdf": L.sdf_surface_loss(sdf[:, :n], ok)}
        if batch.free is not None:
            terms["free"] = L.free_space_loss(sdf[:, n:], out["converged"][:, n:])
        if c.lambda_eikonal:
            xe = self.priors.eikonal_points(cond.shape[0], c.eikonal_points, c.eikonal_sigma)
            terms["eikonal"] = L.eikonal_loss(lambda x: a.canonical_sdf(x, cond), xe)
        use_rgb = c.lambda_rgb > 0 and step >= c.rgb_start
        # the batch is in part order: evenly spread subsets cover every part
        spread = lambda k: torch.linspace(0, n - 1, min(k, n), device=cond.device).long()  # noqa: E731
        if c.lambda_normal > 0 and c.normal_points:
            sub = spread(c.normal_points)
            normals, _ = a.normals_and_color(out["xc"][:, sub], cond, tfs, color=False,
                                             create_graph=True)  # fmt: skip
            if ok[:, sub].any():
                diff = (normals - batch.normals[:, sub]).norm(dim=-1)
                terms["normal"] = diff[ok[:, sub]].mean()
        if use_rgb and c.color_points:
            sub = spread(c.color_points)
            rgb = self._colors(out["xc"][:, sub], cond, tfs)
            terms["rgb"] = L.color_loss(rgb, batch.colors[:, sub], ok[:, sub])
        return terms

    def _colors(self, xc: Tensor, cond: Tensor, tfs: Tensor) -> Tensor:
        """Predicted colours (B, K, 3) at canonical correspondences xc (B, K, 3) for the RGB
        loss, with everything the texture field reads held fixed — the correspondence, its
        deformed normal, the geometry network's features and condition embedding (seed §2.7;
        the official code gives colour points no correction term) — so colour errors train
        the texture field alone and never push the skinning or the geometry."""
        return self.avatar.normals_and_color(xc.detach(), cond, tfs, texture_only=True)[1]

    def _scan_terms(self, batch: PointBatch, cond: Tensor, tfs: Tensor, step: int):
        c, a = self.cfg, self.avatar
        starts = self._starts(batch.points, batch.anchors, tfs)
        out = a.query(batch.points, cond, tfs, batch.labels, differentiable=True, starts=starts)
        terms = {"occ": L.occupancy_loss(out["logits"], batch.occupancy)}
        if c.lambda_bone:
            terms["bone"] = L.bone_occupancy_loss(a, self.priors, cond)
        use_rgb = c.lambda_rgb > 0 and step >= c.rgb_start
        # surface points: the face points of the normal loss, then the level loss's points
        # (one search, differentiable: they train geometry and skinning), then the colour
        # samples (searched without gradients: colours train the texture field alone)
        n_normal = batch.normal_count if c.lambda_normal > 0 else 0
        first = batch.normal_count - n_normal  # face points are searched for the normal loss only
        m = batch.normal_count + batch.level_count
        if m > first or use_rgb:
            starts = self._starts(batch.surface, batch.surface_anchors, tfs)
            part = lambda s: None if starts is None else starts[:, s]  # noqa: E731
            if m > first:
                surf = a.query(batch.surface[:, first:m], cond, tfs, None, differentiable=True,
                               starts=part(slice(first, m)))  # fmt: skip
                ok = surf["converged"]
                if batch.level_count:
                    terms["level"] = L.sdf_surface_loss(
                        sdf_from_score(surf["logits"][:, n_normal:]), ok[:, n_normal:]
                    )
                if n_normal and ok[:, :n_normal].any():
                    normals, _ = a.normals_and_color(surf["xc"][:, :n_normal], cond, tfs,
                                                     color=False, create_graph=True)  # fmt: skip
                    diff = (normals - batch.surface_normals[:, :n_normal]).pow(2).sum(-1)
                    terms["normal"] = diff[ok[:, :n_normal]].mean()
            if use_rgb and batch.surface.shape[1] > m:
                color_starts = part(slice(m, None))
                if color_starts is None and c.color_registration_starts:
                    color_starts = self._starts(batch.surface, batch.surface_anchors, tfs, True)
                    color_starts = None if color_starts is None else color_starts[:, m:]
                with torch.no_grad():
                    surf = a.query(batch.surface[:, m:], cond, tfs, None, starts=color_starts)
                rgb = self._colors(surf["xc"], cond, tfs)
                terms["rgb"] = L.color_loss(rgb, batch.surface_colors[:, m:], surf["converged"])
        return terms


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


def surface_error_mm(avatar: XAvatar, frames: list[CloudFrame], points: int, rng, device) -> float:
    """Held-out RGB-D error: mean |SDF| (mm) of random depth points of each frame, queried
    without part labels (as at inference).  Points without a converged correspondence count
    with the SDF their fallback logit gives (+0.33 m): a field that loses them is penalised."""
    total, count = 0.0, 0
    for f in frames:
        idx = rng.integers(0, len(f.points), points)
        x = torch.from_numpy(f.points[idx])[None].to(device)
        with torch.no_grad():
            out = avatar.query(x, f.cond[None].to(device), f.tfs[None].to(device), None)
        total += float(sdf_from_score(out["logits"][0]).abs().sum()) * 1000
        count += points
    return total / count


def _rng_state(rng: np.random.Generator) -> str:
    # JSON, not a pickled dict: checkpoints load with weights_only=True
    return json.dumps(rng.bit_generator.state)


def _set_rng_state(rng: np.random.Generator, state: str) -> None:
    rng.bit_generator.state = json.loads(state)


def _truncate_rows(path: Path, keep) -> None:
    """Rewrite a CSV log keeping its header and the rows whose integer ``step`` passes ``keep``."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    kept = rows[:1] + [r for r in rows[1:] if r and r[0].isdigit() and keep(int(r[0]))]
    if len(kept) != len(rows):
        tmp = path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            csv.writer(f).writerows(kept)
        os.replace(tmp, path)


class RunLogger:
    """log.csv / val.csv (and TensorBoard scalars when the package is installed); a no-op on
    ranks other than 0."""

    def __init__(
        self, out: Path, resume_step: int | None, enabled: bool, tensorboard: bool,
        val_metric: str = VAL_METRIC["scan"],
    ) -> None:  # fmt: skip
        """``resume_step``: continue the logs of a resumed run at this step — rows a killed run
        wrote after its last checkpoint are dropped, so every step is logged exactly once."""
        self.enabled, self.val_metric = enabled, val_metric
        self.tb = None
        if not enabled:
            return
        log_path, val_path = out / "log.csv", out / "val.csv"
        fresh = resume_step is None or not log_path.exists()
        if not fresh:
            _truncate_rows(log_path, lambda step: step < resume_step)
            _truncate_rows(val_path, lambda step: step <= resume_step)
        self._log = open(log_path, "w" if fresh else "a", newline="")
        self._val = open(val_path, "w" if fresh else "a", newline="")
        self.log_rows, self.val_rows = csv.writer(self._log), csv.writer(self._val)
        if fresh:
            self.log_rows.writerow(["step", "total", *LOSS_TERMS, "s_per_it", "points_per_s"])
            self.val_rows.writerow(["step", val_metric])
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # optional: CSV logs are always written
                log.debug("tensorboard is not installed; writing CSV logs only")
            else:
                self.tb = SummaryWriter(str(out / "tensorboard"))

    def losses(self, step: int, values: dict[str, float], dt: float, n_points: int) -> None:
        if not self.enabled:
            return
        row = [f"{values.get(k, float('nan')):.6f}" for k in ("total", *LOSS_TERMS)]
        self.log_rows.writerow([step, *row, f"{dt:.4f}", f"{n_points / dt:.1f}"])
        self._log.flush()
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(f"loss/{k}", v, step)
            self.tb.add_scalar("perf/s_per_it", dt, step)

    def validation(self, step: int, value: float) -> None:
        if not self.enabled:
            return
        self.val_rows.writerow([step, f"{value:.5f}"])
        self._val.flush()
        if self.tb is not None:
            self.tb.add_scalar(f"val/{self.val_metric}", value, step)

    def close(self) -> None:
        if self.enabled:
            self._log.close()
            self._val.close()
            if self.tb is not None:
                self.tb.close()


class Trainer:
    """One neural fit: ``setup`` (fresh or ``resume``), then ``fit`` runs ``step`` /
    ``validate`` / ``save`` to the configured number of steps.

    record: what lands in config.json (its ``config`` is ``asdict(config)``); rank: this
    process's DDP rank (0 without DDP).
    """

    def __init__(
        self,
        out: Path,
        record: RunRecord,
        config: NeuralConfig,
        device: str,
        resume: bool = False,
        rank: int = 0,
        distributed: bool = False,
    ) -> None:
        self.out, self.record, self.config, self.resumed = Path(out), record, config, resume
        self.cfg = config.train
        self.device = check_device(device)
        self.rank, self.distributed = rank, distributed
        self.mode = record.mode
        self.is_main = rank == 0
        self.start_step = 0
        self.init_info = {"cached": True, "seconds": 0.0}
        self.poses: PoseOffsets | None = None
        self.average: dict[str, Tensor] | None = None  # TrainConfig.weight_average
        self._resumed_average: dict[str, Tensor] | None = None

    # ---- setup ---------------------------------------------------------------------------
    def _prior_vertices(self, body: BodyModel, subject: Subject) -> np.ndarray | None:
        """The canonical clothed surface of the ``displaced`` geometry prior, fitted to the
        train scans (None for other priors, and when resuming: the checkpoint holds it)."""
        if self.config.model.geometry_prior != "displaced" or self.resumed:
            return None  # (fit_neural refuses a clothed prior in the wrong mode)
        start = time.perf_counter()
        fit = fit_displacements(subject, body, every=self.cfg.prior_fit_every)
        tau = self.cfg.prior_max_spread
        keep = np.clip(2 - fit.spread / tau, 0, 1) if tau > 0 else np.ones(len(fit.spread))
        offsets = smooth_on_mesh(fit.offsets * keep[:, None], body.faces.cpu().numpy(),
                                 self.cfg.prior_smoothing)  # fmt: skip
        log.info("displaced prior: offsets fitted to every %d. train frame (mean %.1f mm; "
                 "%.0f %% of the vertices keep them whole, %.0f %% not at all; %.1f s)",
                 self.cfg.prior_fit_every, 1000 * float(np.linalg.norm(offsets, axis=1).mean()),
                 100 * float((keep == 1).mean()), 100 * float((keep == 0).mean()),
                 time.perf_counter() - start)  # fmt: skip
        return canonical_displaced_vertices(body, offsets)

    def _prior_surfaces(self, body: BodyModel, subject: Subject) -> list | None:
        """The ``scans`` geometry prior's carried train scans, or the ``depth`` prior's fused
        train depth images (None for the other priors and when resuming)."""
        prior = self.config.model.geometry_prior
        if prior not in ("scans", "depth") or self.resumed:
            return None
        start = time.perf_counter()
        if prior == "depth":
            hands = (int(PartLabel.LEFT_HAND), int(PartLabel.RIGHT_HAND))
            surface = fused_depth_surface(subject, body, self.cfg.prior_depth_frames, hands)
            log.info("depth prior: %d train depth images fused in the canonical pose, %d "
                     "vertices (%.1f s)", self.cfg.prior_depth_frames, len(surface[0]),
                     time.perf_counter() - start)  # fmt: skip
            return [surface]
        surfaces = canonical_scans(subject, body, self.cfg.prior_scan_frames)
        log.info("scans prior: %d train scans carried into the canonical pose (%.1f s)",
                 len(surfaces), time.perf_counter() - start)  # fmt: skip
        return surfaces

    def _search_prior_surfaces(self) -> None:
        """``prior_carry = "search"``: move the scans prior's carried vertices onto the roots of
        the initialised deformer (its correspondence search from the nearest-vertex carry, so
        that the prior's surface forward-skins back onto the scan with the field the training
        starts from, diffused weights included) and rebuild the prior.  Vertices whose search
        does not converge keep the nearest-vertex carry."""
        start = time.perf_counter()
        by_key = {(f.take, f.frame): f for f in self.frames}
        refined, kept = [], []
        picks = spread_frames(self.subject, self.cfg.prior_scan_frames)
        for (take, i), (xc0, faces) in zip(picks, self.prior_surfaces, strict=True):
            f = by_key[(take.name, take.frames[i])]
            xd = torch.from_numpy(np.asarray(f.scan.vertices, np.float32))[None]
            x0 = torch.from_numpy(xc0)
            xc, ok, _ = self.avatar.deformer.search_from(xd, f.tfs[None], x0[None, :, None])
            refined.append((torch.where(ok[0], xc[0, :, 0], x0).numpy(), faces))
            kept.append(float(ok.float().mean()))
        self.prior_surfaces = refined
        self.avatar.prior = build_prior(self.config.model, self.body, surfaces=refined)
        log.info("scans prior: carried vertices searched (%.0f %% converged; %.1f s)",
                 100 * float(np.mean(kept)), time.perf_counter() - start)  # fmt: skip

    def setup(self, body: BodyModel, subject: Subject) -> None:
        seed = self.record.seed
        torch.manual_seed(seed)  # network initialisation is part of the seeded run
        self.body, self.subject = body, subject
        self.prior_surfaces = self._prior_surfaces(body, subject)
        self.avatar = XAvatar(self.config.model, body, self._prior_vertices(body, subject),
                              self.prior_surfaces)  # fmt: skip
        torch.manual_seed(seed + self.rank)
        self.rng = np.random.default_rng(seed + self.rank)
        self.val_rng = np.random.default_rng(1234)
        log.info("loading the train frames of %s (%s)", subject.root, self.mode)
        self.frames = self._load(subject, body, "train")
        self.val_frames = self._load(subject, body, "test", 4) if "test" in subject.takes else []
        rig = make_rig(body, self.cfg.rig)
        if self.cfg.optimize_poses:
            # offsets live with the body model (on the CPU): the bone transforms are computed
            # there each step and moved to the device
            self.poses = PoseOffsets(BodyParams.cat([f.params for f in self.frames]))
        opt_state = None
        if self.resumed:
            opt_state = self.resume()
        else:
            self.init_info = initialise(self.avatar, body, self.cfg.init_steps, seed, rig=rig,
                                        diffusion=self.cfg.skinning_diffusion)  # fmt: skip
            log.info(
                "initialisation: %s (%.1f s)",
                "cached" if self.init_info["cached"] else "pre-trained",
                self.init_info["seconds"],
            )
            scans = self.prior_surfaces is not None and self.config.model.geometry_prior == "scans"
            if scans and self.cfg.prior_carry == "search":
                self._search_prior_surfaces()
            if self.is_main:
                self.out.mkdir(parents=True, exist_ok=True)
                write_run_record(self.out, self.record)
        self.avatar.to(self.device)
        if self.cfg.weight_average > 0:  # name → averaged parameter
            source = self._resumed_average or dict(self.avatar.named_parameters())
            self.average = {name: source[name].detach().clone().to(self.device)
                            for name, _ in self.avatar.named_parameters()}  # fmt: skip
        priors = L.BodyPriors(body, rig=rig).to(self.device)
        self.step_module: nn.Module = TrainStep(self.avatar, priors, self.cfg)
        if self.distributed:
            if not torch.distributed.is_initialized():
                backend = "nccl" if self.device.type == "cuda" else "gloo"
                torch.distributed.init_process_group(backend)
            self.step_module = nn.parallel.DistributedDataParallel(
                self.step_module, find_unused_parameters=True
            )
        skinning = self.avatar.deformer.skinning
        slow = []  # the voxel field's part grids (box 0 is the whole body), at their own rate
        if self.cfg.part_skinning_lr_scale != 1.0 and isinstance(skinning, VoxelSkinningField):
            slow = list(skinning.logits)[1:]
        texture = []  # the texture field, at its own rate
        if self.cfg.texture_lr_scale != 1.0:
            texture = list(self.avatar.color_net.parameters())
            if self.avatar.color_grid is not None:
                texture += list(self.avatar.color_grid.parameters())
        own_rate = {id(q) for q in slow + texture}
        groups = [{"params": [q for q in self.avatar.parameters() if id(q) not in own_rate],
                   "lr": self.cfg.lr}]  # fmt: skip
        if slow:
            groups.append({"params": slow, "lr": self.cfg.lr * self.cfg.part_skinning_lr_scale})
        if texture:
            groups.append({"params": texture, "lr": self.cfg.lr * self.cfg.texture_lr_scale})
        self.network_groups = len(groups)
        if self.poses is not None:  # a last group: the pose offsets, at their own rate
            groups.append({"params": list(self.poses.parameters()), "lr": self.cfg.pose_lr})
        self.base_lrs = [g["lr"] for g in groups]
        # the fused kernel: one pass over the ~12M voxel logits instead of a dozen (CPU and CUDA)
        self.opt = torch.optim.Adam(groups, fused=self.device.type in ("cpu", "cuda"))
        if opt_state is not None:
            self.opt.load_state_dict(opt_state)

    def _load(self, subject: Subject, body: BodyModel, split: str, every: int = 1):
        """Frames of ``split``: scans (scan mode) or point clouds (rgbd; free-space pools for
        the train frames when the config samples them)."""
        if self.mode != "rgbd":
            return load_frames(subject, split, body, every)
        free = self.cfg.free_points > 0 and split == "train"
        return load_cloud_frames(subject, split, body, every, self.cfg.cloud_max_distance,
                                 free_space=free, seed=self.record.seed)  # fmt: skip

    def resume(self) -> dict:
        """Model, step and RNG states from the last checkpoint; returns the optimiser state."""
        ckpt = load_checkpoint(self.out)
        try:
            self.avatar.load_state_dict(ckpt.get("model_raw", ckpt["model"]))
            self._resumed_average = ckpt["model"] if "model_raw" in ckpt else None
            if self.poses is not None:
                self.poses.load_state_dict(ckpt["poses"])
            self.start_step = int(ckpt["step"])
            torch.set_rng_state(ckpt["torch_rng"])
            _set_rng_state(self.rng, ckpt["numpy_rng"])
            _set_rng_state(self.val_rng, ckpt["val_rng"])
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise XAvatarError(
                f"{self.out}: the checkpoint does not match this run ({type(exc).__name__})"
            ) from exc
        return ckpt["optimizer"]

    # ---- one iteration -------------------------------------------------------------------
    def step(self, step: int) -> tuple[dict[str, float], int]:
        """One optimiser step; returns the loss values and the number of points used."""
        c = self.cfg
        pick = self.rng.choice(
            len(self.frames), c.frames_per_batch, replace=len(self.frames) < c.frames_per_batch
        )
        fs = [self.frames[i] for i in pick]
        if self.mode == "rgbd":
            batch = sample_cloud_batch(fs, c.points_per_frame, self.rng, c.part_aware,
                                       hands_from_cloud=self.poses is not None,
                                       free_points=c.free_points)  # fmt: skip
        else:
            batch = sample_batch(fs, c.points_per_frame, c.sigma, self.rng, c.part_aware,
                                 c.normal_points, c.color_points, c.uniform_fraction,
                                 c.uniform_pad, hands_from_scan=self.poses is not None,
                                 color_by_part=c.color_sampling == "parts",
                                 n_level=c.level_points)  # fmt: skip
        batch = _to(batch, self.device)
        if self.poses is not None:  # the frames' refined poses, differentiable
            cond, tfs = self.poses.inputs(self.body, torch.as_tensor(pick))
            cond, tfs = cond.to(self.device), tfs.to(self.device)
        else:
            cond = torch.stack([f.cond for f in fs]).to(self.device)
            tfs = torch.stack([f.tfs for f in fs]).to(self.device)
        warm = min(1.0, (step + 1) / c.warmup_steps) if c.warmup_steps else 1.0
        # the networks' rate may decay (lr_final); the pose offsets follow their own schedule
        network = warm * lr_decay(step, c.warmup_steps, c.steps, c.lr_final)
        factors = [network] * self.network_groups + [warm * pose_decay(step, c.pose_decay_steps)]
        for group, lr, factor in zip(self.opt.param_groups, self.base_lrs, factors,
                                     strict=False):  # fmt: skip
            group["lr"] = lr * factor
        terms = self.step_module(batch, cond, tfs, step)
        if self.poses is not None:
            terms["pose_prior"] = self.poses.prior()
            terms["total"] = terms["total"] + c.lambda_pose_prior * terms["pose_prior"]
        self.opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        if c.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.avatar.parameters(), c.grad_clip)
        self.opt.step()
        if self.average is not None:
            decay = min(c.weight_average, (1 + step) / (10 + step))
            with torch.no_grad():
                for name, p in self.avatar.named_parameters():
                    self.average[name].lerp_(p, 1.0 - decay)
        values = {k: float(v.detach()) for k, v in terms.items()}
        return values, batch.points.shape[0] * batch.points.shape[1]

    def validate(self) -> float:
        """Held-out occupancy accuracy (scan) or mean |SDF| in mm (rgbd): VAL_METRIC."""
        measure = surface_error_mm if self.mode == "rgbd" else occupancy_accuracy
        return measure(self.avatar, self.val_frames, self.cfg.val_points, self.val_rng,
                       self.device)  # fmt: skip

    def save(self, step: int) -> None:
        if not self.is_main:
            return
        model = self.avatar.state_dict()
        state = {
            "model": model,
            "optimizer": self.opt.state_dict(),
            "step": step,
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": _rng_state(self.rng),
            "val_rng": _rng_state(self.val_rng),
        }
        if self.average is not None:  # animation reads the average, training resumes raw
            state["model_raw"] = model
            state["model"] = {**model, **{k: v.clone() for k, v in self.average.items()}}
        if self.poses is not None:
            state["poses"] = self.poses.state_dict()
            frames = [(f.take, f.frame) for f in self.frames]
            write_refined_params(self.out, self.subject, "train", frames, self.poses.params())
        save_checkpoint(self.out, state)

    # ---- the loop ------------------------------------------------------------------------
    def fit(self, steps: int) -> dict:
        c = self.cfg
        metric = VAL_METRIC[self.mode]
        logger = RunLogger(self.out, self.start_step if self.resumed else None, self.is_main,
                           c.tensorboard, metric)  # fmt: skip
        last_save = time.perf_counter()
        history: list[tuple[float, float]] = []
        val_acc = None
        t_start = time.perf_counter()
        try:
            if self.is_main and self.val_frames and self.start_step == 0:
                val_acc = self.validate()
                logger.validation(0, val_acc)
                log.info("held-out %s at step 0: %.4f", metric, val_acc)
            bar = Progress(desc="train", total=steps, initial=self.start_step, enabled=self.is_main)
            for step in range(self.start_step, steps):
                t0 = time.perf_counter()
                values, n_points = self.step(step)
                dt = time.perf_counter() - t0
                history.append((values["total"], dt))
                if step % c.log_every == 0 or step == steps - 1:
                    logger.losses(step, values, dt, n_points)
                bar.set_postfix(loss=f"{values['total']:.4f}")
                bar.update()
                done = step + 1
                now = time.perf_counter()
                overdue = now - last_save >= 60 * c.checkpoint_minutes
                if done % c.checkpoint_every == 0 or done == steps or overdue:
                    self.save(done)
                    last_save = now
                if self.is_main and self.val_frames and (done % c.val_every == 0 or done == steps):
                    val_acc = self.validate()
                    logger.validation(done, val_acc)
                    log.info("step %d: held-out %s %.4f", done, metric, val_acc)
            bar.close()
        finally:
            logger.close()
        if steps <= self.start_step and not (self.out / "checkpoints" / "last.pt").exists():
            self.save(self.start_step)
        its = [dt for _, dt in history]
        return {
            "steps": steps,
            "start_step": self.start_step,
            "seconds": time.perf_counter() - t_start,
            "s_per_it": float(np.median(its)) if its else None,
            "first_loss": history[0][0] if history else None,
            "last_loss": history[-1][0] if history else None,
            "val_accuracy": val_acc if self.mode == "scan" else None,
            "val_surface_mm": val_acc if self.mode == "rgbd" else None,
            "init": self.init_info,
            "pose_offsets": self._offset_summary(),
        }

    def _offset_summary(self) -> dict | None:
        """Mean / max joint-rotation offset (deg) of the refined poses (None without them)."""
        if self.poses is None:
            return None
        angles = self.poses.offset_angles().rad2deg()
        return {"mean_deg": float(angles.mean()), "max_deg": float(angles.max()),
                "refined_params": str(self.out / REFINED_DIR)}  # fmt: skip


def lr_decay(step: int, warmup: int, steps: int, final: float) -> float:
    """Factor of the learning rate at ``step``: 1 until the end of the warm-up, then a cosine
    to ``final`` at the last step (``final`` = 1: constant) — :func:`pose_decay`'s cosine,
    started at the end of the warm-up."""
    return pose_decay(max(step - warmup, 0), steps - 1 - warmup, final)


def pose_decay(step: int, steps: int, final: float = 0.01) -> float:
    """Factor of the pose learning rate at ``step``: a cosine from 1 to ``final`` over
    ``steps`` steps, then ``final`` (1 throughout when ``steps`` is 0)."""
    if steps <= 0:
        return 1.0
    t = min(step / steps, 1.0)
    return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * t))


def _to(batch: PointBatch | CloudBatch, dev: torch.device) -> PointBatch | CloudBatch:
    if isinstance(batch, CloudBatch):
        names = ("points", "normals", "colors", "weights")
        if batch.free is not None:
            batch.free = batch.free.to(dev)
    else:
        names = ("points", "occupancy", "surface", "surface_colors", "surface_normals")
    for k in (*names, "labels", "anchors", "surface_anchors"):
        if getattr(batch, k, None) is not None:
            setattr(batch, k, getattr(batch, k).to(dev))
    return batch


def _config_changes(given: dict, stored: dict, prefix: str = "") -> list[str]:
    """Dotted names of the fields whose values differ between two asdict trees."""
    out = []
    for k, v in given.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and isinstance(stored.get(k), dict):
            out += _config_changes(v, stored[k], name + ".")
        elif json.loads(json.dumps(v)) != stored.get(k):
            out.append(name)
    return out


def fit_neural(
    data: str | Path | None,
    out: str | Path,
    config: NeuralConfig | None,
    method: str,
    *,
    mode: str = "scan",
    body: str | None = None,
    body_model_dir: str | Path | None = None,
    max_steps: int | None = None,
    device: str = "cpu",
    seed: int | None = None,
    resume: bool = False,
    force: bool = False,
) -> dict:
    """Fit a neural method into the run folder ``out``; returns a summary (steps, seconds,
    s/it, first/last loss, validation accuracy).

    ``config``: the method's resolved config (None with ``resume``: the run's own); its
    ``model.geometry`` must be the ``mode``'s (:data:`MODE_GEOMETRY`; a resumed run keeps its
    own mode).  With
    ``resume`` the run continues exactly where its checkpoint left off (model, optimiser, step,
    torch and numpy RNG states); ``data``, ``config`` and ``seed`` may be left out, and if given
    must match the run's (only ``train.steps`` / ``max_steps`` may grow).
    """
    if mode not in MODE_GEOMETRY:
        raise XAvatarError(f"unknown --mode {mode!r}; choose scan or rgbd")
    if not resume and config is not None and config.model.geometry != MODE_GEOMETRY[mode]:
        raise XAvatarError(
            f"--mode {mode} trains the {MODE_GEOMETRY[mode]} geometry, but the config has "
            f"--model.geometry {config.model.geometry} (leave it out: --mode picks the preset)"
        )
    if not resume and config is not None:
        prior = config.model.geometry_prior  # the clothed priors read their mode's input
        needs = {"displaced": "scan", "scans": "scan", "depth": "rgbd"}.get(prior, mode)
        if needs != mode:
            raise XAvatarError(f"the {prior} geometry prior needs --mode {needs}; with --mode "
                               f"{mode} use --model.geometry-prior "
                               f"{'depth' if mode == 'rgbd' else 'scans'} or body")  # fmt: skip
    check_device(device)
    out = Path(out)
    rank = int(os.environ.get("RANK", "0"))
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1 or torch.distributed.is_initialized()
    if max_steps is not None and max_steps < 0:
        raise XAvatarError("--max-steps must be ≥ 0")
    if rank == 0:  # only rank 0 looks at the folder (the others would see its new files)
        prepare_run_dir(out, resume, force)
    if resume:
        record, config = _resumed_run(out, method, data, config, seed)
        subject = Subject.open(record.subject)
        body_model = build_body(record.body)
    else:
        if config is None or data is None:
            raise XAvatarError("a new run needs --data and a config")
        subject = Subject.open(data)
        body_dir = Path(body_model_dir) if body_model_dir else None
        body_model = open_subject_body(subject, body, body_dir)
        config = replace(config, model=replace(config.model), train=replace(config.train))
        if max_steps is not None:
            config.train.steps = max_steps
        record = _new_record(method, config, subject, body_model, body_dir, mode, seed or 0)
    if distributed and config.train.optimize_poses:
        raise XAvatarError(
            "--train.optimize-poses runs in one process only (not under torchrun): the pose "
            "offsets are not synchronised between ranks"
        )
    steps = max_steps if max_steps is not None else config.train.steps
    trainer = Trainer(out, record, config, device, resume, rank, distributed)
    with _determinism(config.train.deterministic):
        trainer.setup(body_model, subject)
        if resume and steps != trainer.start_step and rank == 0:
            record.config = asdict(replace(config, train=replace(config.train, steps=steps)))
            write_run_record(out, record)
        return trainer.fit(steps)


#: The geometry each input mode trains: occupancy from scans, an SDF from RGB-D (seed §2.6).
MODE_GEOMETRY = {"scan": "occupancy", "rgbd": "sdf"}


def _new_record(
    method: str,
    config: NeuralConfig,
    subject: Subject,
    body: BodyModel,
    body_dir: Path | None,
    mode: str,
    seed: int,
) -> RunRecord:
    gender = subject.gender if subject.gender in ("male", "female") else "neutral"
    shape = [float(x) for x in subject.shape]
    return RunRecord(
        method=method,
        config=asdict(config),
        subject=str(subject.root.resolve()),
        body=BodySpec(body.name, str(body_dir) if body_dir else None, shape, gender),
        mode=mode,
        seed=seed,
    )


def _resumed_run(
    out: Path, method: str, data, config: NeuralConfig | None, seed: int | None
) -> tuple[RunRecord, NeuralConfig]:
    """The record and config of the run to resume; a given value that differs from the run's
    own (subject, seed, any config field but the step count) is refused."""
    record = read_run_record(out)
    if record.method != method:
        raise XAvatarError(f"--resume: {out} is a {record.method} run, not {method}")
    stored = NeuralConfig.from_dict(record.config)
    if config is not None:
        changed = [k for k in _config_changes(asdict(config), record.config) if k != "train.steps"]
        if changed:
            raise XAvatarError(
                f"--resume: {out} was trained with other settings "
                f"({', '.join(changed)}); leave them out to continue it"
            )
        stored.train.steps = config.train.steps
    if data is not None and Path(data).resolve() != Path(record.subject):
        raise XAvatarError(f"--resume: {out} was trained on {record.subject}, not {data}")
    if seed is not None and seed != record.seed:
        raise XAvatarError(f"--resume: {out} was trained with --seed {record.seed}")
    return record, stored


@contextmanager
def _determinism(on: bool):
    """One thread and deterministic algorithms while ``on`` (restored afterwards)."""
    if not on:
        yield
        return
    threads, was = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(was)
