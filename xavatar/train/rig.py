"""The rig a neural avatar's skinning is supervised with (``TrainConfig.rig``).

* ``full`` — the body model's own skinning weights and joints, fingers, jaw and eyes included
  (X-Avatar).
* ``body_only`` — finger weights folded onto each wrist, jaw and eye weights onto the head, so
  hands and face are rigid, and no joint targets at the folded bones: what a method without face
  and hand skinning supervision starts from (the SNARF baseline; the paper ran SNARF on SMPL,
  which has no finger or face bones at all).  It keeps those bones, so it can still learn them
  from occupancy through implicit differentiation.
"""

from dataclasses import dataclass

import torch
from torch import Tensor

from xavatar.body.base import BodyModel

#: Share of each wrist / head weight that the body-only rig spreads evenly over the finger /
#: jaw / eye bones: a field fitted to exact zeros sits in saturated softmax logits that Adam
#: cannot move within a CPU run (measured: finger weight 0.0002 after 135 steps), which would
#: freeze the hands rather than leave them to be learned.
BODY_ONLY_SPREAD = 0.02


@dataclass(frozen=True)
class Rig:
    """Skinning targets over the body model's bones.

    name: "full" or "body_only"; skinning_weights (V, J) per body vertex; bone_map (J,): the
    bone each bone is folded onto (itself when kept).
    """

    name: str
    skinning_weights: Tensor
    bone_map: tuple[int, ...]

    @property
    def kept_bones(self) -> list[int]:
        """Bones (root excluded) whose joints get skinning targets."""
        return [c for c in range(1, len(self.bone_map)) if self.bone_map[c] == c]

    def cache_tag(self) -> str:
        """What distinguishes this rig in cache keys ("" for the full rig)."""
        return "" if self.name == "full" else f"body-only/2 spread {BODY_ONLY_SPREAD}"


def body_only_bone_map(body: BodyModel) -> list[int]:
    """(J,) the bone each bone becomes in the body-only rig: bones below the head (jaw, eyes)
    and below each wrist (fingers) map to the head / that wrist, all others to themselves."""
    hands = [body.bone_groups[g].tolist() for g in ("left_hand", "right_hand")]
    # a hand group's root is its one bone whose parent lies outside the group
    anchors = [body.bone_names.index("head")]
    anchors += [i for g in hands for i in g if body.parents[i] not in g]
    target = list(range(body.num_bones))
    for j in range(body.num_bones):
        k = j
        while k >= 0 and k not in anchors:
            k = body.parents[k]
        if k >= 0:
            target[j] = k
    return target


def body_only_skinning_weights(body: BodyModel, spread: float = 0.0) -> Tensor:
    """(V, J) skinning weights of the body-only rig (:func:`body_only_bone_map`).

    ``spread`` (in [0, 1)): share of each head / wrist weight then spread evenly over the
    bones folded into it — no information on where fingers are, but not exactly zero either,
    so that a learned field starting here can still grow finger and jaw weights."""
    if not 0 <= spread < 1:
        raise ValueError(f"spread must be in [0, 1), not {spread}")
    target = body_only_bone_map(body)
    w = body.skinning_weights
    folded = torch.zeros_like(w)
    folded.index_add_(1, torch.tensor(target, device=w.device), w)
    if spread > 0:
        for a in sorted({t for j, t in enumerate(target) if t != j}):
            below = [j for j, t in enumerate(target) if t == a and j != a]
            share = folded[:, a] * spread
            folded[:, a] -= share
            folded[:, below] += share[:, None] / len(below)
    return folded


def make_rig(body: BodyModel, name: str = "full") -> Rig:
    """The rig ``name`` ("full" or "body_only") of ``body``."""
    if name == "full":
        return Rig("full", body.skinning_weights, tuple(range(body.num_bones)))
    if name == "body_only":
        weights = body_only_skinning_weights(body, BODY_ONLY_SPREAD)
        return Rig("body_only", weights, tuple(body_only_bone_map(body)))
    raise ValueError(f"unknown rig {name!r}; use full or body_only")
