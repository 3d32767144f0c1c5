"""The avatar: canonical occupancy + texture fields and a learned forward deformer.

All geometry is in the xavatar world frame; canonical space is the body model's star pose.
Shapes: B frames, N points, I init bones, C condition size.

Both geometries (``ModelConfig.geometry``) are read through one inside-positive *score*: the
occupancy logit, or for an SDF avatar ``score = −SDF_SCALE · sdf`` (sdf in metres, negative
inside).  So max-pooling the score over correspondence candidates is the SDF's min-pooling
(seed §2.6), the surface is the score's zero level set in both, and pooling, mesh extraction,
normals and held-out checks are shared; the SDF losses read :meth:`XAvatar.canonical_sdf`.
"""

import numpy as np
import torch
from torch import Tensor, nn

from xavatar.body.base import BodyModel
from xavatar.body.parts import GROUP_OF_PART, PartLabel
from xavatar.model.config import ModelConfig
from xavatar.model.deformer import ForwardDeformer
from xavatar.model.networks import ImplicitMLP
from xavatar.model.prior import PRIOR_SLOPE, BodySDFPrior
from xavatar.model.skinning import MLPSkinningField, VoxelSkinningField
from xavatar.model.texture import FeatureGrid

#: Occupancy logit given to candidates that did not converge (X-Avatar: −100; for an SDF
#: avatar that is an SDF of +100 / SDF_SCALE = +0.33 m, "far outside").
INVALID_LOGIT = -100.0
#: Score per metre of signed distance of an SDF avatar (the body prior's slope, so that with the
#: prior an SDF avatar's field is exactly the occupancy avatar's: body SDF plus a residual).
SDF_SCALE = PRIOR_SLOPE


def sdf_from_score(score: Tensor) -> Tensor:
    """An SDF avatar's signed distance (m) from its score (e.g. :meth:`XAvatar.query`'s
    logits), any shape."""
    return score / -SDF_SCALE


#: Geometry priors: the MLP is a residual on a precomputed signed distance (model/prior.py).
PRIORS = ("body", "displaced", "scans", "depth")


def _part_boxes(body: BodyModel, cfg: ModelConfig, prior: bool = False):
    """Voxel-grid boxes: the canonical body bbox, then both hands and the head."""
    body_res = cfg.prior_body_res if prior else cfg.voxel_body_res
    part_res = cfg.prior_part_res if prior else cfg.voxel_part_res
    v = body.canonical_vertices.detach().cpu()
    labels = body.part_labels.cpu()
    pad = 0.05
    boxes = [(v.min(0).values - pad, v.max(0).values + pad, body_res)]
    for lab in (PartLabel.LEFT_HAND, PartLabel.RIGHT_HAND):
        p = v[labels == lab]
        boxes.append((p.min(0).values - 0.03, p.max(0).values + 0.03, part_res))
    p = v[(labels == PartLabel.FACE) | (labels == PartLabel.EYES_MOUTH)]
    boxes.append((p.min(0).values - 0.04, p.max(0).values + 0.04, part_res))
    return boxes


def build_prior(cfg: ModelConfig, body: BodyModel, vertices: np.ndarray | None = None,
                surfaces: list | None = None) -> BodySDFPrior:  # fmt: skip
    """The geometry prior of ``cfg`` over the canonical surface ``vertices`` (V, 3) of the body
    mesh (default: the naked body) or the median of ``surfaces`` [(vertices, faces)] (with
    the ``depth`` prior joined with the naked body's)."""
    boxes = _part_boxes(body, cfg, prior=True)
    basis = body.expression_basis().cpu().numpy() if cfg.prior_expressions else None
    naked = body.canonical_vertices.detach().cpu().numpy()
    if vertices is None:
        vertices = naked
    labels = body.part_labels.cpu().numpy()
    gain = np.ones(len(labels), np.float32)
    gain[np.isin(labels, (PartLabel.LEFT_HAND, PartLabel.RIGHT_HAND))] = cfg.residual_scale_hands
    gain[np.isin(labels, (PartLabel.FACE, PartLabel.EYES_MOUTH))] = cfg.residual_scale_face
    return BodySDFPrior(np.asarray(vertices, np.float32), body.faces.cpu().numpy(), boxes,
                        support=cfg.support_distance, expression_basis=basis,
                        expression_box=boxes[-1], surfaces=surfaces,
                        union_body=bool(surfaces) and cfg.geometry_prior == "depth",
                        gain_vertices=naked, vertex_gain=gain)  # fmt: skip


class XAvatar(nn.Module):
    """Geometry field f_occ(x_c, θ_b, ψ), texture field f_rgb(x_c, n_d, F, θ_b, ψ), deformer.

    The body model supplies the kinematic tree, bone groups and the canonical bounding box; it
    is not stored (build the avatar with the same body model to load a checkpoint).
    """

    def __init__(self, cfg: ModelConfig, body: BodyModel,
                 prior_vertices: np.ndarray | None = None,
                 prior_surfaces: list | None = None) -> None:  # fmt: skip
        """``prior_vertices`` (V, 3): the canonical surface of the ``displaced`` geometry prior
        (:func:`xavatar.train.displacements.canonical_displaced_vertices`); ``prior_surfaces``
        [(vertices, faces)]: the ``scans`` prior's carried train scans
        (:func:`xavatar.train.displacements.canonical_scans`), median-combined, or the
        ``depth`` prior's fused surface
        (:func:`xavatar.train.displacements.fused_depth_surface`).  Without
        either the prior starts from the naked body, as when a checkpoint is about to be
        loaded (its state holds the prior's distances)."""
        super().__init__()
        self.cfg = cfg
        cond_dim = body.condition_dim
        # the condition the fields see: all of (θ_b, ψ), or θ_b only (expression part zeroed)
        mask = torch.ones(cond_dim)
        if cfg.condition == "pose":
            mask[3 * body.n_body :] = 0
        elif cfg.condition != "pose_expression":
            raise ValueError(f"unknown condition {cfg.condition!r}")
        self.register_buffer("cond_mask", mask, persistent=False)
        self.expression_start = 3 * body.n_body  # where ψ starts in the condition
        if cfg.geometry not in ("occupancy", "sdf"):
            raise ValueError(f"unknown geometry {cfg.geometry!r}")
        self.geometry = cfg.geometry
        self.shape_net = ImplicitMLP(
            3, 1, cfg.shape_width, cfg.shape_depth, frequencies=cfg.frequencies, cond_dim=cond_dim,
            cond_embed=cfg.cond_embed, skip=cfg.shape_skip,
            geometric_init=None if cfg.geometry_prior in PRIORS else cfg.geometry,
        )  # fmt: skip
        self.prior = None
        if cfg.geometry_prior in PRIORS:
            # a residual on top of the body: default init, zero bias (a ±1 logit ≈ ±3 mm start)
            with torch.no_grad():
                self.shape_net.layers[-1].bias.zero_()
            self.prior = build_prior(cfg, body, prior_vertices, prior_surfaces)
        elif cfg.geometry_prior != "none":
            raise ValueError(f"unknown geometry prior {cfg.geometry_prior!r}")
        self.color_grid = None
        if cfg.color_grid_channels:
            boxes = _part_boxes(body, cfg)
            lo, hi = boxes[0][0] - 0.05, boxes[0][1] + 0.05  # loose clothes reach farther out
            self.color_grid = FeatureGrid(
                [(lo, hi, cfg.color_grid_res), (*boxes[3][:2], cfg.color_grid_head_res)],
                cfg.color_grid_channels,
            )
        self.color_net = ImplicitMLP(
            6, 3, cfg.color_width, cfg.color_depth, frequencies=cfg.frequencies,
            cond_dim=cfg.cond_embed + cfg.shape_width + cfg.color_grid_channels, cond_embed=0,
            skip=cfg.color_skip,
        )  # fmt: skip
        if cfg.skinning == "mlp":
            field = MLPSkinningField(body.parents, cfg.skin_width, cfg.skin_depth)
        elif cfg.skinning == "voxel":
            field = VoxelSkinningField(body.parents, _part_boxes(body, cfg))
        else:
            raise ValueError(f"unknown skinning field {cfg.skinning!r}")
        self.deformer = ForwardDeformer(
            field, cfg.broyden_steps, cfg.broyden_tolerance, cfg.broyden_divergence, cfg.chunk
        )
        for g, idx in body.bone_groups.items():
            self.register_buffer(f"group_{g}", idx.clone(), persistent=False)
        v = body.canonical_vertices.detach()
        center = (v.min(0).values + v.max(0).values) / 2
        half = (v.max(0).values - v.min(0).values).max() / 2 * 1.3
        self.register_buffer("bbox_min", center - half)
        self.register_buffer("bbox_max", center + half)

    def bones(self, group: str) -> Tensor:
        return getattr(self, f"group_{group}")

    # ---- canonical space -----------------------------------------------------------------
    def canonical_occupancy(self, xc: Tensor, cond: Tensor) -> Tensor:
        """Occupancy logits at canonical points xc (B, …, 3) for conditions cond (B, C)
        (``BodyModel.condition``; the parts this avatar is not conditioned on are ignored)."""
        cond = cond * self.cond_mask
        c = cond.view(cond.shape[0], *([1] * (xc.ndim - 2)), cond.shape[-1])
        return self._score(self.shape_net(xc, c)[..., 0], xc, cond)

    def canonical_sdf(self, xc: Tensor, cond: Tensor) -> Tensor:
        """Signed distance (m, negative inside) at canonical xc (B, …, 3) → (B, …); an SDF
        avatar only (an occupancy logit has no metric meaning)."""
        if self.geometry != "sdf":
            raise ValueError("canonical_sdf needs an SDF avatar (model.geometry = 'sdf')")
        return sdf_from_score(self.canonical_occupancy(xc, cond))

    def _score(self, out: Tensor, xc: Tensor, cond: Tensor) -> Tensor:
        """The geometry network's raw output (B, …) at xc (B, …, 3) → the inside-positive
        score (B, …).  With the body prior the network is a residual in score units for both
        geometries (the prior moved by the masked condition's expression when it has an
        expression basis); without it an SDF network outputs metres (geometric init: a
        sphere's SDF)."""
        if self.prior is not None:
            return self.prior(out, xc, cond[:, self.expression_start :])
        return out if self.geometry == "occupancy" else -SDF_SCALE * out

    def normals_and_color(
        self, xc: Tensor, cond: Tensor, tfs: Tensor, color: bool = True, create_graph: bool = False,
        texture_only: bool = False,
    ) -> tuple[Tensor, Tensor | None]:
        """Deformed-space normals n_d (B, N, 3) and colours (B, N, 3) in [0, 1] at canonical xc.

        n_d = −normalise(J⁻ᵀ ∇_xc f): the occupancy gradient mapped through the inverse
        skinning Jacobian (occupancy grows inward, so the outward normal is its negative).
        ``texture_only``: the colours' inputs from the geometry (normal, condition embedding;
        its features always are) are detached, so a colour loss trains the texture field
        alone."""
        with torch.enable_grad():
            x = xc if xc.requires_grad else xc.detach().requires_grad_(True)
            masked = cond * self.cond_mask
            out, embedded, feature = self.shape_net(x, masked[:, None, :], return_features=True)
            logit = self._score(out[..., 0], x, masked)
            grad = torch.autograd.grad(logit.sum(), x, create_graph=create_graph)[0]
            _, jac = self.deformer.jacobian(x, tfs, create_graph=create_graph)
            if not create_graph:
                jac = jac.detach()
            n = torch.linalg.solve(jac.transpose(-1, -2), grad.unsqueeze(-1)).squeeze(-1)
            normals = -n / n.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        rgb = None
        if color:
            if texture_only:
                rgb = self._rgb(x, normals.detach(), embedded.detach(), feature)
            else:
                rgb = self._rgb(x, normals, embedded, feature)
        return normals, rgb

    def _rgb(self, x: Tensor, normals: Tensor, embedded: Tensor, feature: Tensor) -> Tensor:
        cond_rgb = [embedded.expand(*feature.shape[:-1], -1), feature]
        if self.color_grid is not None:
            cond_rgb.append(self.color_grid(x))
        cond_rgb = torch.cat(cond_rgb, dim=-1)
        return torch.sigmoid(self.color_net(torch.cat([x, normals], dim=-1), cond_rgb))

    def color(self, xc: Tensor, normals: Tensor, cond: Tensor,
              features: tuple[Tensor, Tensor] | None = None) -> Tensor:  # fmt: skip
        """Colours (B, N, 3) in [0, 1] at canonical xc (B, N, 3) for given deformed-space
        normals (B, N, 3) — e.g. the posed mesh's vertex normals, which skips the two gradients
        :meth:`normals_and_color` takes (the field's normal of the same surface).
        ``features``: the geometry network's (embedding, feature) at xc from
        :meth:`occupancy_and_features`, to skip its forward pass."""
        if features is None:
            _, *features = self.occupancy_and_features(xc, cond)
        return self._rgb(xc, normals, *features)

    def occupancy_and_features(self, xc: Tensor, cond: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`canonical_occupancy` at xc (B, N, 3) → score (B, N), with the texture
        field's inputs from the same pass: condition embedding (B, 1, E) and the geometry
        network's last hidden features (B, N, W)."""
        masked = cond * self.cond_mask
        out, embedded, feature = self.shape_net(xc, masked[:, None, :], return_features=True)
        return self._score(out[..., 0], xc, masked), embedded, feature

    # ---- deformed space ------------------------------------------------------------------
    def query(
        self,
        xd: Tensor,
        cond: Tensor,
        tfs: Tensor,
        labels: Tensor | None = None,
        differentiable: bool = False,
        starts: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Occupancy of deformed points.

        xd (B, N, 3), cond (B, C), tfs (B, J, 4, 4) canonical → posed; labels (N,) part labels
        or None (every point then starts from the "full" bone set).  Each point's candidates are
        max-pooled over its init bones — for an SDF avatar the min-pooling of the SDF
        (non-converged candidates count as logit −100); with
        ``differentiable`` the chosen root gets implicit-differentiation gradients.
        ``starts`` (B, N, 3), optional: one canonical start per point (non-finite: none, e.g.
        :meth:`ForwardDeformer.starts_from_weights` of the registration); a point searches
        from it alone, and from its init bones only where that does not converge in some frame.
        Returns logits (B, N) (the score: occupancy logit, or −SDF_SCALE · sdf), xc (B, N, 3),
        converged (B, N) bool.
        """
        b, n, _ = xd.shape
        xc = xd.new_zeros(b, n, 3)
        ok = torch.zeros(b, n, dtype=torch.bool, device=xd.device)
        todo = torch.arange(n, device=xd.device)
        if starts is not None:
            cand, conv, _ = self.deformer.search_from(xd, tfs, starts[:, :, None])
            xc, ok = cand[:, :, 0], conv[:, :, 0]
            todo = (~ok).any(0).nonzero().squeeze(-1)
        for group, idx in self._init_groups(todo, labels).items():
            cand, conv, res = self.deformer.search(xd[:, idx], tfs, self.bones(group))
            with torch.no_grad():
                occ = self.canonical_occupancy(cand, cond)  # (B, n, I)
                occ = torch.where(conv, occ, torch.full_like(occ, INVALID_LOGIT))
                # no converged candidate: fall back to the smallest residual
                best = torch.where(conv.any(-1), occ.argmax(-1), res.argmin(-1))
            xc[:, idx] = torch.gather(cand, 2, best[..., None, None].expand(-1, -1, 1, 3))[:, :, 0]
            ok[:, idx] = conv.any(-1)
        if differentiable:
            xc = self.deformer.implicit_correction(xc, tfs)
            value = self.canonical_occupancy(xc, cond)
        else:
            with torch.no_grad():
                value = self.canonical_occupancy(xc, cond)
        value = torch.where(ok, value, torch.full_like(value, INVALID_LOGIT))
        return {"logits": value, "xc": xc, "converged": ok}

    @staticmethod
    def _init_groups(points: Tensor, labels: Tensor | None) -> dict[str, Tensor]:
        """Bone group → indices among ``points`` (P,) of the points it initialises: each part's
        group, or every point from "full" without labels."""
        if labels is None:
            return {"full": points} if points.numel() else {}
        groups: dict[str, Tensor] = {}
        sub = labels[points]
        for lab in torch.unique(sub).tolist():
            g = GROUP_OF_PART[PartLabel(lab)]
            idx = points[sub == lab]
            groups[g] = torch.cat([groups[g], idx]) if g in groups else idx
        return groups
