"""Clothing and hair for synthetic subjects: soft region masks on the body template, and a
pose-dependent, non-rigid displacement of the posed body surface.

The clothed surface is the posed body pushed out along its normals by

    d(x, θ) = thickness(x) + wrinkles(x, θ)

plus a posed-space hem lift, where ``thickness`` encodes a loose shirt (2.5 cm, with a visible
hem ledge over the trousers), trousers (1.3 cm) and a hair volume (up to 4.5 cm at the back of
the head), and ``wrinkles`` are folds whose amplitude grows with elbow, knee and hip flexion:
geometry that a learned avatar can only reproduce by conditioning on the pose.
"""

from dataclasses import dataclass

import numpy as np

from xavatar.body.anny_backend import AnnyBody
from xavatar.body.parts import PartLabel


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


@dataclass
class GarmentMasks:
    """Per template vertex (V,) in [0, 1] (float32) plus the template coordinates they use."""

    shirt: np.ndarray
    pants: np.ndarray
    hair: np.ndarray
    shoes: np.ndarray
    sleeve: np.ndarray  # position along the arm (0 shoulder … 1 wrist), for sleeve folds
    leg: np.ndarray  # position along the leg (0 hip … 1 ankle)

    @property
    def clothing(self) -> np.ndarray:
        return np.maximum(np.maximum(self.shirt, self.pants), np.maximum(self.hair, self.shoes))


def _along_limb(v: np.ndarray, joints: dict, start: str, end: str) -> np.ndarray:
    """Position (V,) in [0, 1] of each vertex along its side's limb from ``start`` to ``end``
    (bone-name stems; .L on the +X side)."""
    out = np.zeros(len(v), np.float32)
    for side in ("L", "R"):
        a, b = joints[f"{start}.{side}"], joints[f"{end}.{side}"]
        s = np.clip(((v - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        on_side = (v[:, 0] > 0) == (side == "L")
        out[on_side] = s[on_side]
    return out


def garment_masks(body: AnnyBody) -> GarmentMasks:
    w = body.skinning_weights.numpy()
    names = body.bone_names
    v = body.canonical_vertices.numpy()
    labels = body.part_labels.numpy()

    def mass(prefixes: tuple[str, ...]) -> np.ndarray:
        cols = [i for i, n in enumerate(names) if n.startswith(prefixes)]
        return w[:, cols].sum(1)

    torso = mass(("spine", "clavicle", "shoulder01", "upperarm", "neck01"))
    forearm = mass(("lowerarm01",))
    legs = mass(("pelvis", "upperleg", "lowerleg"))
    feet = mass(("foot", "toe"))
    skin = (labels == PartLabel.FACE) | (labels == PartLabel.EYES_MOUTH)
    skin |= (labels == PartLabel.LEFT_HAND) | (labels == PartLabel.RIGHT_HAND)

    j = {n: body.canonical_joints[i].numpy() for i, n in enumerate(names)}
    # sleeves end at mid-forearm; position along the arm from shoulder to wrist
    sleeve = _along_limb(v, j, "upperarm01", "wrist")
    arm_cut = _smoothstep((0.72 - sleeve) / 0.04)
    shirt = _smoothstep((torso + forearm * arm_cut - 0.3) / 0.4) * (1 - skin)
    neck_cut = _smoothstep((j["neck02"][1] - v[:, 1]) / 0.03)
    hem_y = j["root"][1] - 0.12  # shirt covers the hips down to ~12 cm below the pelvis joint
    shirt *= neck_cut * _smoothstep((v[:, 1] - hem_y) / 0.015)
    leg = _along_limb(v, j, "upperleg01", "foot")
    pants = _smoothstep((legs + mass(("spine05",)) - 0.2) / 0.3)
    pants *= _smoothstep((0.93 - leg) / 0.03) * _smoothstep((j["spine04"][1] - v[:, 1]) / 0.03)
    pants = np.maximum(pants, (v[:, 1] < j["spine04"][1]) * (v[:, 1] > j["upperleg01.L"][1] - 0.05)
                       * (1 - skin) * (feet < 0.5) * _smoothstep((0.93 - leg) / 0.03))  # fmt: skip
    shoes = _smoothstep((feet - 0.3) / 0.3) * (1 - skin)
    head = mass(("head",))
    eye_y, head_c = j["eye.L"][1], j["head"]
    rel = v - head_c
    scalp = _smoothstep((head - 0.3) / 0.5) * (1 - skin * (v[:, 1] < eye_y + 0.05))
    back = _smoothstep((0.02 - rel[:, 2]) / 0.08)  # 0 at the face … 1 at the back of the head
    hairline = (eye_y + 0.04) * (1 - back) + (eye_y - 0.11) * back  # longer at the back
    hair = scalp * _smoothstep((v[:, 1] - hairline) / 0.035)
    hair *= 1 - 0.8 * _smoothstep((np.abs(rel[:, 0]) - 0.06) / 0.015) * (1 - back)  # ears
    return GarmentMasks(
        *(np.asarray(x, np.float32) for x in (shirt, pants, hair, shoes, sleeve, leg))
    )


def clothing_displacement(
    masks: GarmentMasks,
    canonical: np.ndarray,
    joint_angles: dict[str, float],
    style: dict[str, float],
) -> np.ndarray:
    """Normal displacement (V,) in metres for one frame.

    ``joint_angles``: flexion magnitudes (rad) of elbow.L/R, knee.L/R, hip.L/R, shoulder.L/R;
    ``style``: per-subject constants (thicknesses, fold wavelength and phase)."""
    d = style["shirt"] * masks.shirt
    d = np.maximum(d, style["pants"] * masks.pants)
    d = np.maximum(
        d, style["hair"] * masks.hair * (0.6 + 0.4 * _smoothstep(-canonical[:, 2] / 0.08))
    )
    d = np.maximum(d, style["shoes"] * masks.shoes)
    left = canonical[:, 0] > 0
    elbow = np.where(left, joint_angles["elbow.L"], joint_angles["elbow.R"])
    knee = np.where(left, joint_angles["knee.L"], joint_angles["knee.R"])
    hip = np.where(left, joint_angles["hip.L"], joint_angles["hip.R"])
    lam, phase = style["fold_wavelength"], style["fold_phase"]
    sleeve_folds = masks.shirt * (masks.sleeve > 0.25) * np.sin(
        2 * np.pi * masks.sleeve * 0.5 / lam + phase) * np.clip(elbow, 0, 2) * 0.006  # fmt: skip
    leg_folds = masks.pants * _smoothstep(1 - np.abs(masks.leg - 0.5) / 0.2) * np.sin(
        2 * np.pi * masks.leg * 0.8 / lam + phase) * np.clip(knee, 0, 2) * 0.006  # fmt: skip
    belly_folds = masks.shirt * (masks.sleeve < 0.05) * np.sin(
        2 * np.pi * canonical[:, 1] / lam + phase) * np.clip(hip, 0, 2) * 0.005  # fmt: skip
    return (d + sleeve_folds + leg_folds + belly_folds).astype(np.float32)
