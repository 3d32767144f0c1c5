"""Posed, coloured meshes of a neural avatar for one frame (what ``animate`` writes).

* ``fast`` — marching cubes of the canonical occupancy conditioned on the frame's θ_b and ψ,
  then forward skinning of the canonical mesh with the learned weights (no root finding);
* ``track`` — as ``fast``, but the canonical surface is extracted once per sequence and then
  moved onto each frame's iso-surface by a few secant steps along its normals (gradient Newton
  steps where those fail; :class:`SurfaceTracker`), re-extracted when tracking fails;
* ``exact`` — marching cubes directly on a posed-space grid, every query root-found with the
  full init set (much slower: the field itself rather than a skinned mesh).

Per-vertex colours come from the texture field at the canonical correspondences.
"""

from typing import Literal

import numpy as np
import torch
from torch import Tensor

from xavatar.model.avatar import XAvatar
from xavatar.model.meshing import extract_mesh, largest_component, remove_interior, vertex_normals

MeshMode = Literal["track", "fast", "exact"]
#: Where the texture field's normal input comes from: the posed mesh's vertex normals (cheap),
#: or the field itself, −J⁻ᵀ∇f (two gradients per vertex: the reference).
NormalSource = Literal["mesh", "field"]
#: What happens to skinned surface inside another part of the posed avatar (fast / track).
InteriorSurface = Literal["remove", "keep"]
#: Canonical points coloured per texture-field call (memory bound).
COLOR_CHUNK = 50_000


@torch.no_grad()
def posed_mesh(
    avatar: XAvatar,
    cond: Tensor,
    tfs: Tensor,
    resolution: int,
    mode: MeshMode = "fast",
    body_vertices: Tensor | None = None,
    normals: NormalSource = "mesh",
    tracker: "SurfaceTracker | None" = None,
    interior: InteriorSurface = "remove",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The avatar's surface in one pose.

    cond (1, C) body condition, tfs (1, J, 4, 4) canonical → posed bone transforms,
    body_vertices (V, 3) the posed body (``exact`` mode grids a box around it); ``tracker``:
    the sequence's :class:`SurfaceTracker` (``track`` mode; one per sequence, frames in order).
    ``normals``: the texture field's normal input (``"field"`` is the reference; ``"mesh"``
    uses the posed mesh's area-weighted vertex normals, the same surface's normal at a fraction
    of the cost; measured in benchmarks/bench_animate.py).  ``interior``: in ``fast`` and
    ``track`` mode, "remove" drops the skinned surface that lies inside another part of the
    posed avatar (:func:`~xavatar.model.meshing.remove_interior`: posed occupancy is the union
    over correspondences, as ``exact`` mode's grid computes it); "keep" leaves the
    self-intersecting skinned mesh as it is.
    Returns vertices (Nv, 3) float, faces (Nf, 3) int, colours (Nv, 3) uint8.
    """
    dev = avatar.bbox_min.device
    cond, tfs = cond.to(dev), tfs.to(dev)
    features = None  # the texture field's inputs, where tracking already computed them
    bvh = None  # the tracked surface's posed BVH, refitted frame after frame
    if mode == "track":
        if tracker is None:
            raise ValueError("track mode needs the sequence's SurfaceTracker")
        xc, f = tracker.surface(cond)
        features = tracker.features
        v = xc[0].cpu().numpy()
        xd = avatar.deformer.forward_skinning(xc, tfs)[0].cpu().numpy()
        if interior == "remove":
            bvh = tracker.posed_bvh(xd)
    elif mode == "fast":
        v, f = canonical_surface(avatar, cond, resolution)
        xc = torch.from_numpy(v)[None].to(dev)
        xd = avatar.deformer.forward_skinning(xc, tfs)[0].cpu().numpy()
    elif mode == "exact":
        if body_vertices is None:
            raise ValueError("exact mode needs the posed body vertices (its grid's box)")
        body_v = body_vertices.cpu().numpy()
        lo, hi = body_v.min(0) - 0.15, body_v.max(0) + 0.15

        def deformed(x: Tensor) -> Tensor:
            return avatar.query(x[None].to(dev), cond, tfs)["logits"][0]

        v, f, _ = extract_mesh(deformed, lo, hi, resolution)
        v, f = largest_component(v, f)
        xc = avatar.query(torch.from_numpy(v)[None].to(dev), cond, tfs)["xc"]
        xd = v
    else:
        raise ValueError(f"unknown mesh mode {mode!r}; use fast or exact")
    xd = np.asarray(xd)
    remove = interior == "remove" and mode != "exact"  # exact mode's grid already is the union
    # the posed mesh's normals serve the interior probes and the texture field's input (the
    # kept vertices' normals: computed before removal, so the surface they lie on decides)
    posed_normals = None
    if remove or normals == "mesh":
        posed_normals = vertex_normals(xd, f) if len(f) else np.zeros_like(xd, np.float32)
    if remove:
        xd, f, kept = remove_interior(xd, f, bvh=bvh, normals=posed_normals)
        if len(kept) < xc.shape[1]:
            posed_normals = posed_normals[kept]
            index = torch.from_numpy(kept).to(dev)
            xc = xc[:, index]
            if features is not None:
                features = (features[0], features[1][:, index])
    colors = np.full((len(xd), 3), 200, np.uint8)
    if len(xd):  # the posed mesh's vertices (after any interior removal)
        if normals == "mesh":
            n = torch.from_numpy(posed_normals).float()[None].to(dev)
        rgb = []
        for s in range(0, xc.shape[1], COLOR_CHUNK):
            part = slice(s, s + COLOR_CHUNK)
            if normals == "mesh":
                given = None if features is None else (features[0], features[1][:, part])
                c = avatar.color(xc[:, part].float(), n[:, part], cond, given)
            else:
                _, c = avatar.normals_and_color(xc[:, part], cond, tfs)
            rgb.append(c[0].detach().cpu().numpy())
        colors = (np.clip(np.concatenate(rgb), 0, 1) * 255).astype(np.uint8)
    return xd, f, colors


@torch.no_grad()
def canonical_surface(
    avatar: XAvatar, cond: Tensor, resolution: int
) -> tuple[np.ndarray, np.ndarray]:
    """The largest component of the canonical iso-surface for cond (1, C): multi-resolution
    marching cubes in the avatar's box → vertices (V, 3) float, faces (F, 3) int."""
    dev = avatar.bbox_min.device

    def canonical(x: Tensor) -> Tensor:
        return avatar.canonical_occupancy(x[None].to(dev), cond)[0]

    lo, hi = avatar.bbox_min.cpu().numpy(), avatar.bbox_max.cpu().numpy()
    v, f, _ = extract_mesh(canonical, lo, hi, resolution)
    return largest_component(v, f)


class SurfaceTracker:
    """The canonical surface of a sequence, extracted once and then tracked.

    Frame to frame only the condition (θ_b, ψ) changes, and with it the canonical iso-surface
    moves by millimetres to centimetres (folds, expressions).  Instead of marching cubes per
    frame, each vertex moves along its normal (the canonical mesh's outward vertex normal, so
    the triangulation stays valid) onto the frame's iso-surface f = 0 of the occupancy logit,
    by up to ``steps`` secant steps t ← t + f / s, where s = −∂f/∂n is the logit's slope along
    the normal, measured from the last two evaluations of that vertex (its previous frame's
    slope for the first step).  Every step is one forward pass, no gradient.  Where that fails
    — a vertex still farther than ``tolerance`` (m, estimated |f| / s) from the iso-surface
    after its steps, e.g. where the topology changes — the whole surface is re-extracted at
    full resolution (``extractions`` counts those).  Compared with per-frame extraction in
    tests/model/test_extract.py and benchmarks/bench_animate.py.

    Each frame starts with one forward pass over all vertices; only vertices whose estimated
    distance — |f| over ``slack`` × their last slope — is at least ``settled`` (m) take steps
    (right after an extraction every vertex takes one, from a slope probed ``probe`` m inside).
    The passes' hidden features serve the texture field (``features``: (embedding, features)
    at exactly the returned vertices, or None right after an extraction).
    """

    def __init__(self, avatar: XAvatar, resolution: int, steps: int = 3,
                 tolerance: float = 1e-3, max_step: float = 0.01,
                 max_failures: float = 0.005, slack: float = 0.8,
                 settled: float = 5e-4, probe: float = 1e-3) -> None:  # fmt: skip
        self.avatar, self.resolution, self.steps = avatar, resolution, steps
        self.tolerance, self.max_step, self.max_failures = tolerance, max_step, max_failures
        self.slack, self.settled, self.probe = slack, settled, probe
        self.vertices: Tensor | None = None  # (1, V, 3) canonical
        self.faces: np.ndarray | None = None
        self.slope: Tensor | None = None  # (1, V) −∂f/∂n last measured at each vertex
        self.features: tuple[Tensor, Tensor] | None = None
        self.extractions = 0
        self.stepped = 0  # vertices that took steps in the last tracked frame
        self.newton = 0  # of those, vertices that took gradient steps
        self._bvh = None  # the posed surface's TriangleBVH (same faces until re-extraction)
        self._normal_cache: tuple[Tensor, Tensor] | None = None  # (vertices, their normals)

    def surface(self, cond: Tensor) -> tuple[Tensor, np.ndarray]:
        """Canonical vertices (1, V, 3) and faces (F, 3) of the iso-surface for cond (1, C)."""
        if self.vertices is not None:
            moved, distance, slope, features = self._secant(self.vertices, cond)
            failed = ~torch.isfinite(distance) | (distance > self.tolerance)
            if float(failed.float().mean()) <= self.max_failures:
                self.vertices, self.slope, self.features = moved, slope, features
                return moved, self.faces
        self._extract(cond)
        return self.vertices, self.faces

    def _extract(self, cond: Tensor) -> None:
        v, f = canonical_surface(self.avatar, cond, self.resolution)
        self.vertices, self.faces = torch.from_numpy(v)[None].to(self.avatar.bbox_min.device), f
        self.slope, self.features = None, None
        self._bvh = None
        self.extractions += 1

    def posed_bvh(self, posed: np.ndarray):
        """A :class:`~xavatar.ops.embree.TriangleBVH` of the tracked surface at its posed
        vertices (V, 3): built after each extraction, refitted on later frames (the faces stay
        the same); None where Embree does not load (callers fall back to the numpy path)."""
        from xavatar.ops import embree

        if not embree.available():
            return None
        if self._bvh is None:
            self._bvh = embree.TriangleBVH(posed, self.faces)
        else:
            self._bvh.update(posed)
        return self._bvh

    @torch.no_grad()
    def _secant(self, x: Tensor, cond: Tensor):
        """Secant steps along the normals towards f = 0 where needed, gradient (Newton) steps
        where the secant does not work; returns the points (1, V, 3), an estimate of their
        distance |f| / s (m) to the iso-surface (1, V), the slopes s (1, V) and the texture
        features at the returned points."""
        dev = x.device
        normal = self._normals(x)
        given, x = x, x[0].clone()
        score, embedded, feature = self.avatar.occupancy_and_features(x[None], cond)
        score, feature = score[0], feature[0].clone()
        if self.slope is None:  # just extracted: probe every vertex's slope once
            inner = self.avatar.canonical_occupancy((x - self.probe * normal)[None], cond)[0]
            slope = (inner - score) / self.probe
            active = torch.arange(len(x), device=dev)
        else:
            slope = self.slope[0].clone()
            cautious = score.abs() / (self.slack * slope).clamp_min(1e-6)  # the slope may fall
            active = (cautious >= self.settled).nonzero().squeeze(-1)
        distance = score.abs() / slope.clamp_min(1e-6)
        self.stepped = active.numel()
        # where the logit does not fall outward along the normal (a slope ≤ 0: the normal
        # misses the surface there), or a secant step made it rise, the gradient takes over
        newton = [active[slope[active] <= 0]]
        active = active[slope[active] > 0]
        f, s = score[active], slope[active]
        for _ in range(self.steps):
            if active.numel() == 0:
                break
            t = (f / s).clamp(-self.max_step, self.max_step)
            moved = x[active] + t[:, None] * normal[active]
            f_new, _, feat_new = self.avatar.occupancy_and_features(moved[None], cond)
            f_new, feat_new = f_new[0], feat_new[0]
            secant = (f - f_new) / torch.where(t.abs() > 1e-9, t, torch.ones_like(t))
            good = (secant > 0) & torch.isfinite(f_new) & (t.abs() > 1e-9)
            newton.append(active[~good])
            active, f_new, s = active[good], f_new[good], secant[good]
            x[active], feature[active] = moved[good], feat_new[good]
            score[active], slope[active] = f_new, s
            estimate = f_new.abs() / s
            distance[active] = estimate
            keep = estimate >= self.settled
            active, f, s = active[keep], f_new[keep], s[keep]
        newton.append(active[distance[active] > self.tolerance])  # the secant did not get there
        newton = torch.cat(newton)
        self.newton = newton.numel()
        if newton.numel():
            self._newton(x, newton, cond, distance, slope, feature)
        # no vertex stepped: the same tensor back, so that its cached normals stay valid
        out = x[None] if self.stepped or self.newton else given
        return out, distance[None], slope[None], (embedded, feature[None])

    def _normals(self, x: Tensor) -> Tensor:
        """The canonical mesh's vertex normals (V, 3) at x (1, V, 3), recomputed only when x is
        not the tensor they were last computed for (most frames no vertex moves)."""
        if self._normal_cache is None or self._normal_cache[0] is not x:
            n = vertex_normals(x[0].cpu().numpy(), self.faces)
            self._normal_cache = (x, torch.from_numpy(n).to(x.device))
        return self._normal_cache[1]

    def _gradient(self, x: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            logit = self.avatar.canonical_occupancy(xg, cond)
            grad = torch.autograd.grad(logit.sum(), xg)[0]
        return logit.detach(), grad

    def _newton(self, x: Tensor, index: Tensor, cond: Tensor, distance: Tensor, slope: Tensor,
                feature: Tensor) -> None:  # fmt: skip
        """Newton steps x ← x − f ∇f / |∇f|² (at most ``max_step`` each) for the vertices
        ``index`` of x (V, 3), in place, with their distance |f| / |∇f|, slope (|∇f|, an upper
        bound of the slope along any direction) and features (V, W) at the end."""
        for _ in range(self.steps):
            logit, grad = self._gradient(x[None, index], cond)
            norm2 = grad[0].pow(2).sum(-1).clamp_min(1e-12)
            step = (logit[0] / norm2)[:, None] * grad[0]
            step = step * (self.max_step / step.norm(dim=-1, keepdim=True).clamp_min(self.max_step))
            x[index] -= step
        logit, grad = self._gradient(x[None, index], cond)
        slope[index] = grad[0].norm(dim=-1)
        distance[index] = logit[0].abs() / slope[index].clamp_min(1e-6)
        feature[index] = self.avatar.occupancy_and_features(x[None, index], cond)[2][0]
