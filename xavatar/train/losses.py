"""X-Avatar losses (seed §2.7, reference §4.4) and their prior samples on the body model."""

import torch
from torch import Tensor
from torch.nn import functional as F

from xavatar.body.base import BodyModel
from xavatar.body.parts import PartLabel
from xavatar.train.rig import Rig


class BodyPriors:
    """Canonical-space samples from the body model that the skinning/bone losses use."""

    def __init__(self, body: BodyModel, points_per_bone: int = 5, rig: Rig | None = None) -> None:
        """``rig``: the joint targets are those of its kept bones — the body-only rig leaves out
        the joints of finger, jaw and eye bones (the SNARF baseline's bone bootstrap has no hand
        or face joints, as SNARF on SMPL has none).  Default: every bone."""
        j = body.canonical_joints.detach()
        parents = body.parents
        # bones as parent → child segments longer than 5 mm (Anny has coincident heads)
        pairs = [(p, c) for c, p in enumerate(parents) if p >= 0 and (j[c] - j[p]).norm() > 5e-3]
        self.bone_parent = torch.tensor([p for p, _ in pairs])
        self.bone_child = torch.tensor([c for _, c in pairs])
        self.points_per_bone = points_per_bone
        # joint targets: half own bone, half parent bone (X-Avatar's two one-hot targets)
        n = body.num_bones
        target = torch.zeros(n - 1, n)
        for c in range(1, n):
            target[c - 1, c] += 0.5
            target[c - 1, parents[c]] += 0.5
        keep = torch.tensor(rig.kept_bones) if rig is not None else torch.arange(1, n)
        self.joints = j[keep]
        self.joint_targets = target[keep - 1]
        labels = body.part_labels
        fh = (
            (labels == PartLabel.FACE)
            | (labels == PartLabel.LEFT_HAND)
            | (labels == PartLabel.RIGHT_HAND)
        )
        fh |= labels == PartLabel.EYES_MOUTH
        self.surface_points = body.canonical_vertices.detach()[fh]
        self.surface_weights = body.skinning_weights[fh]
        self.body_points = body.canonical_vertices.detach()[labels == PartLabel.BODY]
        self.vertex_weights = body.skinning_weights.detach()  # (V, J): registration starts
        self._j = j

    def bone_points(self, generator: torch.Generator | None = None) -> Tensor:
        """(K·P, 3) points along every bone, jittered along the segment (clamped to it)."""
        t = torch.linspace(0, 1, self.points_per_bone)
        t = (
            t + torch.randn(len(self.bone_parent), self.points_per_bone, generator=generator) * 0.1
        ).clamp(0, 1)
        a, b = self._j[self.bone_parent], self._j[self.bone_child]
        return (a[:, None] + t[..., None] * (b - a)[:, None]).reshape(-1, 3)

    def eikonal_points(self, batch: int, count: int, sigma: float) -> Tensor:
        """(B, count, 3) canonical samples of the eikonal loss: random body-labelled canonical
        vertices plus N(0, sigma²) offsets (X-Avatar's RGB-D off-surface set)."""
        dev = self.body_points.device
        idx = torch.randint(0, len(self.body_points), (batch, count), device=dev)
        return self.body_points[idx] + torch.randn(batch, count, 3, device=dev) * sigma

    def to(self, device) -> "BodyPriors":
        for k in ("bone_parent", "bone_child", "joints", "joint_targets", "surface_points",
                  "surface_weights", "body_points", "vertex_weights", "_j"):  # fmt: skip
            setattr(self, k, getattr(self, k).to(device))
        return self


def occupancy_loss(logits: Tensor, target: Tensor) -> Tensor:
    return F.binary_cross_entropy_with_logits(logits, target)


def bone_occupancy_loss(avatar, priors: BodyPriors, cond: Tensor) -> Tensor:
    pts = priors.bone_points().to(cond.device)
    logits = avatar.canonical_occupancy(pts[None].expand(cond.shape[0], -1, -1), cond)
    return F.binary_cross_entropy_with_logits(logits, torch.ones_like(logits))


def joint_skinning_loss(avatar, priors: BodyPriors) -> Tensor:
    return F.mse_loss(avatar.deformer.weights(priors.joints), priors.joint_targets)


def surface_skinning_loss(avatar, priors: BodyPriors, count: int = 2000) -> Tensor:
    idx = torch.randint(
        0, len(priors.surface_points), (count,), device=priors.surface_points.device
    )
    w = avatar.deformer.weights(priors.surface_points[idx])
    return F.mse_loss(w, priors.surface_weights[idx])


def sdf_surface_loss(sdf: Tensor, mask: Tensor) -> Tensor:
    """Mean |sdf| (m) over the on-surface points where ``mask`` (same shape, bool) holds: every
    observed RGB-D point lies on the surface (seed §2.6's L1 term)."""
    return sdf.abs()[mask].mean() if mask.any() else sdf.sum() * 0.0


def free_space_loss(sdf: Tensor, mask: Tensor) -> Tensor:
    """Mean relu(−sdf) over free-space points where ``mask`` holds: a point the depth shows to
    be empty must not be inside (no pull on points that are already outside)."""
    return torch.relu(-sdf)[mask].mean() if mask.any() else sdf.sum() * 0.0


def eikonal_loss(sdf_fn, xc: Tensor) -> Tensor:
    """Mean (‖∇ sdf(xc)‖ − 1)² at points xc (…, 3); ``sdf_fn`` maps (…, 3) → (…) (e.g.
    ``lambda x: avatar.canonical_sdf(x, cond)``)."""
    with torch.enable_grad():
        x = xc.detach().requires_grad_(True)
        sdf = sdf_fn(x)
        grad = torch.autograd.grad(sdf.sum(), x, create_graph=True)[0]
    return (grad.norm(dim=-1) - 1).pow(2).mean()


def color_loss(rgb: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """L1 colour loss (seed §2.7): mean absolute difference over channels and the masked
    points; rgb, target (B, K, 3) in [0, 1], mask (B, K) bool (zero when nothing is masked)."""
    if not mask.any():
        return rgb.sum() * 0.0
    return (rgb - target).abs().mean(-1)[mask].mean()
