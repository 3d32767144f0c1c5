"""Initialisation by pre-training on the body model (seed §2.2), cached on disk.

X-Avatar pre-trains geometry and skinning on posed SMPL-X meshes from AMASS.  We pre-train in
canonical space instead — occupancy of the subject-shaped body in its star pose and the body
model's skinning weights (a voxel field is set in closed form) — which needs no root finding and
gives the same starting point: the avatar begins as the naked body with the body's skinning.
Results are cached per body model, shape and model configuration, so the cost is paid once.
"""

import hashlib
import json
import logging
import time
from dataclasses import asdict

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from xavatar.body.base import BodyModel
from xavatar.io import cache_dir
from xavatar.model.avatar import XAvatar
from xavatar.model.skinning import VoxelSkinningField
from xavatar.train.losses import BodyPriors, joint_skinning_loss
from xavatar.train.rig import Rig, make_rig

log = logging.getLogger(__name__)
INIT_VERSION = 1


def template_weight_fn(body: BodyModel, k: int = 4, rig: Rig | None = None):
    """Skinning weights anywhere in canonical space: inverse-distance blend of the k nearest
    canonical body vertices' weights (those of ``rig``; default the body model's own)."""
    v = body.canonical_vertices.detach()
    w = (rig or make_rig(body)).skinning_weights

    def fn(x: torch.Tensor) -> torch.Tensor:
        out = []
        for chunk in x.split(20000):
            dist, idx = torch.cdist(chunk, v).topk(k, largest=False)
            a = 1.0 / (dist + 1e-3)
            out.append((w[idx] * a[..., None]).sum(1) / a.sum(-1, keepdim=True))
        return torch.cat(out)

    return fn


#: Voxels nearer the body than this (m) keep the body's weights during diffusion.
DIFFUSION_BAND = 0.05


def diffuse_weights(weights: torch.Tensor, res: tuple[int, int, int], fixed: torch.Tensor,
                    iterations: int) -> torch.Tensor:  # fmt: skip
    """Harmonic extension of skinning weights on a voxel grid: ``iterations`` Jacobi steps of
    the 6-neighbour average (borders replicated), with the ``fixed`` (V,) voxels held at their
    values.  weights (V, J) in row order of a (D, H, W) grid → (V, J), rows still summing to 1.

    Free space between limbs then blends the bones around it smoothly (a point between the
    knees gets both legs and the pelvis) instead of the nearest limb's weights, which tear a
    loose skirt apart whenever the legs part — the "diffused skinning" of clothed-avatar
    methods (e.g. FITE), here as the initialisation of the voxel field."""
    d, h, w = res
    grid = weights.T.reshape(1, -1, d, h, w)
    keep = fixed.view(1, 1, d, h, w)
    start = grid.clone()
    for _ in range(iterations):
        p = torch.nn.functional.pad(grid, (1, 1, 1, 1, 1, 1), mode="replicate")
        avg = (p[..., 2:, 1:-1, 1:-1] + p[..., :-2, 1:-1, 1:-1] + p[..., 1:-1, 2:, 1:-1]
               + p[..., 1:-1, :-2, 1:-1] + p[..., 1:-1, 1:-1, 2:] + p[..., 1:-1, 1:-1, :-2]) / 6
        grid = torch.where(keep, start, avg)
    return grid.reshape(-1, d * h * w).T.contiguous()


def _cache_key(body: BodyModel, avatar: XAvatar, steps: int, rig: Rig,
               diffusion: int = 0) -> str:  # fmt: skip
    model = asdict(avatar.cfg)
    # pre-training sees the zero condition, so what the fields are conditioned on does not
    # change the start (and earlier caches keep their keys)
    model.pop("condition")
    if model["geometry"] == "occupancy":  # added later: occupancy keys stay as they were
        model.pop("geometry")
    spec = {"body": body.name, "vertices": body.num_vertices, "shape": body.subject_shape.tolist(),
            "model": model, "steps": steps, "version": INIT_VERSION}  # fmt: skip
    if rig.cache_tag():
        spec["skinning"] = rig.cache_tag()
    if diffusion:  # added later: undiffused keys stay as they were
        spec["diffusion"] = [diffusion, DIFFUSION_BAND]
    return hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def initialise(avatar: XAvatar, body: BodyModel, steps: int, seed: int = 0, cache=None,
               rig: Rig | None = None, diffusion: int = 0) -> dict:  # fmt: skip
    """Pre-train ``avatar``'s geometry and skinning on the canonical body (or load the cache).

    ``rig``: the skinning targets (default: the body model's own; the body-only rig gives rigid
    hands and face — the SNARF baseline, which has no face or hand skinning supervision).
    ``diffusion``: Jacobi steps of :func:`diffuse_weights` on a voxel field's body grid
    beyond DIFFUSION_BAND from the body (0: the nearest vertices' weights everywhere).

    Returns {"cached": bool, "seconds": float, "accuracy": canonical occupancy accuracy}."""
    rig = rig or make_rig(body)
    folder = (cache or cache_dir()) / "init"
    path = folder / f"{_cache_key(body, avatar, steps, rig, diffusion)}.pt"
    if path.exists():
        state = torch.load(path, map_location="cpu", weights_only=True)
        avatar.shape_net.load_state_dict(state["shape_net"])
        avatar.deformer.load_state_dict(state["deformer"])
        return {"cached": True, "seconds": 0.0, "accuracy": state["accuracy"]}
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    weight_fn = template_weight_fn(body, rig=rig)
    field = avatar.deformer.skinning
    if isinstance(field, VoxelSkinningField):
        field.fit_to(weight_fn)
        if diffusion:
            centers = field.grids.centers(0)
            near = torch.cat([torch.cdist(c, body.canonical_vertices.detach()).min(-1).values
                              for c in centers.split(4000)])  # fmt: skip
            w = diffuse_weights(weight_fn(centers), field.grids.res[0], near < DIFFUSION_BAND,
                                diffusion)  # fmt: skip
            field.set_weights(0, w)
    mesh = trimesh.Trimesh(
        body.canonical_vertices.detach().numpy(), body.faces.numpy(), process=False
    )
    v = np.asarray(mesh.vertices)
    lo, hi = avatar.bbox_min.numpy(), avatar.bbox_max.numpy()
    sdf = avatar.geometry == "sdf"
    if sdf:  # signed distances to the body: nearest dense surface sample, sign from containment
        tree = cKDTree(np.concatenate([mesh.sample(200_000, seed=seed), v]))
    priors = BodyPriors(body, rig=rig)
    params = [p for p in avatar.shape_net.parameters()]
    if not isinstance(field, VoxelSkinningField):
        params += list(field.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    cond = torch.zeros(1, body.condition_dim)
    n = 4000
    acc = 0.0
    for step in range(steps):
        sigma = rng.choice([0.01, 0.04], (n, 1))
        near = v[rng.integers(0, len(v), n)] + rng.normal(0, 1, (n, 3)) * sigma
        pts = np.concatenate([near, rng.uniform(lo, hi, (n // 8, 3))]).astype(np.float32)
        gt = torch.from_numpy(mesh.ray.contains_points(pts).astype(np.float32))
        x = torch.from_numpy(pts)
        logits = avatar.canonical_occupancy(x[None], cond)[0]
        if sdf:  # an SDF avatar starts as the body's SDF (L1, as its RGB-D surface loss)
            dist = torch.from_numpy(tree.query(pts)[0].astype(np.float32))
            target = torch.where(gt > 0, -dist, dist)
            loss = (avatar.canonical_sdf(x[None], cond)[0] - target).abs().mean()
        else:
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, gt)
        if not isinstance(field, VoxelSkinningField):
            xs = x[: n // 2]
            loss = loss + 10 * torch.nn.functional.mse_loss(field(xs), weight_fn(xs))
            loss = loss + 10 * joint_skinning_loss(avatar, priors)
        opt.zero_grad()
        loss.backward()
        opt.step()
        acc = 0.9 * acc + 0.1 * float(((logits > 0).float() == gt).float().mean()) if step else 0.5
        if step % 100 == 0:
            log.info(
                "init %d/%d  loss %.4f  occupancy accuracy %.3f", step, steps, loss.item(), acc
            )
    folder.mkdir(parents=True, exist_ok=True)
    state = {"shape_net": avatar.shape_net.state_dict(), "deformer": avatar.deformer.state_dict(),
             "accuracy": acc}  # fmt: skip
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    return {"cached": False, "seconds": time.perf_counter() - start, "accuracy": acc}
