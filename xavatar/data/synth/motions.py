"""Procedural motions for synthetic Anny subjects: body motions, hand gestures, expressions.

Rotation axes are derived from the subject's rest skeleton (e.g. an elbow flexes about the axis
perpendicular to its forearm and the forward direction), so motions work for any phenotype.
All angles are in radians, in the xavatar frame (Y up, +Z forward, +X subject's left).

Train and test takes draw from disjoint primitive sets (see ``TRAIN_PROGRAM`` / ``TEST_PROGRAM``):
the test takes combine body motions, gestures and expressions never shown in training.
"""

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from xavatar.body.anny_backend import AnnyBody
from xavatar.body.base import BodyParams
from xavatar.body.lbs import axis_angle_to_matrix, matrix_to_axis_angle
from xavatar.body.pose import params_from_rotations


def _unit(v: np.ndarray) -> np.ndarray:
    return v / (np.linalg.norm(v) + 1e-12)


class Rig:
    """Anatomical rotation axes for an Anny body, from its rest joints."""

    def __init__(self, body: AnnyBody) -> None:
        self.body = body
        self.names = body.bone_names
        with torch.no_grad():
            self.rest = body(body.zero_params(1)).joints[0].numpy().astype(np.float64)
        self.idx = {n: i for i, n in enumerate(self.names)}

    def j(self, name: str) -> np.ndarray:
        return self.rest[self.idx[name]]

    def flex_axis(self, joint: str, child: str, toward=(0.0, 0.0, 1.0)) -> np.ndarray:
        """Axis about which a positive angle swings ``child`` (from ``joint``) toward ``toward``."""
        d = _unit(self.j(child) - self.j(joint))
        t = np.asarray(toward, float)
        t = _unit(t - d * (d @ t))
        return _unit(np.cross(d, t))

    def palm_normal(self, side: str) -> np.ndarray:
        """Unit vector out of the palm of hand ``side`` ("L"/"R")."""
        wrist, middle = self.j(f"wrist.{side}"), self.j(f"finger3-1.{side}")
        index, pinky = self.j(f"finger2-1.{side}"), self.j(f"finger5-1.{side}")
        n = _unit(np.cross(pinky - index, middle - wrist))
        return n if side == "L" else -n


@dataclass
class Pose:
    """Per-bone axis-angle (J, 3) and 52 facial actions for one frame."""

    rotations: np.ndarray
    expression: np.ndarray
    transl: np.ndarray


def _set(rot: np.ndarray, rig: Rig, bone: str, axis: np.ndarray, angle: float) -> None:
    """Compose a rotation onto a bone's local rotation (world axes)."""
    i = rig.idx[bone]
    current = axis_angle_to_matrix(torch.from_numpy(rot[i]).float())
    extra = axis_angle_to_matrix(torch.from_numpy(axis * angle).float())
    rot[i] = matrix_to_axis_angle(extra @ current).numpy()


# ---- body motions: f(rig, phase in [0, 1), amplitude) → rotations edits ---------------------
def walk(rig, rot, t, a):
    s = math.sin(2 * math.pi * t)
    for side, sign in (("L", 1), ("R", -1)):
        hip = rig.flex_axis(f"upperleg01.{side}", f"lowerleg01.{side}")
        _set(rot, rig, f"upperleg01.{side}", hip, 0.45 * a * s * sign)
        knee = rig.flex_axis(f"lowerleg01.{side}", f"foot.{side}", toward=(0, 0, -1))
        _set(rot, rig, f"lowerleg01.{side}", knee, 0.5 * a * max(0.0, -s * sign))
        arm = rig.flex_axis(f"upperarm01.{side}", f"lowerarm01.{side}")
        _set(rot, rig, f"upperarm01.{side}", arm, -0.35 * a * s * sign)
        elbow = rig.flex_axis(f"lowerarm01.{side}", f"wrist.{side}", toward=(0, 1, 0))
        _set(rot, rig, f"lowerarm01.{side}", elbow, 0.3 * a)


def squat(rig, rot, t, a):
    depth = 0.5 - 0.5 * math.cos(2 * math.pi * t)
    for side in ("L", "R"):
        hip = rig.flex_axis(f"upperleg01.{side}", f"lowerleg01.{side}")
        _set(rot, rig, f"upperleg01.{side}", hip, 1.1 * a * depth)
        knee = rig.flex_axis(f"lowerleg01.{side}", f"foot.{side}", toward=(0, 0, -1))
        _set(rot, rig, f"lowerleg01.{side}", knee, 1.6 * a * depth)
        ankle = rig.flex_axis(f"foot.{side}", f"toe3-1.{side}", toward=(0, 1, 0))
        _set(rot, rig, f"foot.{side}", ankle, 0.4 * a * depth)
        arm = rig.flex_axis(f"upperarm01.{side}", f"lowerarm01.{side}")
        _set(rot, rig, f"upperarm01.{side}", arm, 1.0 * a * depth)


def arm_raise(rig, rot, t, a):
    lift = 0.5 - 0.5 * math.cos(2 * math.pi * t)
    for side, sign in (("L", 1), ("R", -1)):
        _set(rot, rig, f"upperarm01.{side}", np.array([0, 0, 1.0]), sign * 1.3 * a * lift)
        elbow = rig.flex_axis(f"lowerarm01.{side}", f"wrist.{side}", toward=(0, 1, 0))
        _set(rot, rig, f"lowerarm01.{side}", elbow, 0.6 * a * lift)


def torso_twist(rig, rot, t, a):
    s = math.sin(2 * math.pi * t)
    for bone in ("spine03", "spine02", "spine01"):
        _set(rot, rig, bone, np.array([0, 1.0, 0]), 0.2 * a * s)
    _set(rot, rig, "neck01", np.array([0, 1.0, 0]), -0.3 * a * s)
    for side, sign in (("L", 1), ("R", -1)):
        _set(rot, rig, f"upperarm01.{side}", np.array([0, 0, 1.0]), sign * 0.4 * a)


def kick(rig, rot, t, a):
    s = max(0.0, math.sin(2 * math.pi * t))
    hip = rig.flex_axis("upperleg01.R", "lowerleg01.R")
    _set(rot, rig, "upperleg01.R", hip, 1.2 * a * s)
    knee = rig.flex_axis("lowerleg01.R", "foot.R", toward=(0, 0, -1))
    _set(rot, rig, "lowerleg01.R", knee, 0.9 * a * (1 - s) * min(1.0, 4 * s))
    for side, sign in (("L", 1), ("R", -1)):
        _set(rot, rig, f"upperarm01.{side}", np.array([0, 0, 1.0]), sign * 0.7 * a)
    _set(rot, rig, "spine02", np.array([1.0, 0, 0]), -0.15 * a * s)


def lunge_reach(rig, rot, t, a):
    s = 0.5 - 0.5 * math.cos(2 * math.pi * t)
    hip = rig.flex_axis("upperleg01.L", "lowerleg01.L")
    _set(rot, rig, "upperleg01.L", hip, 0.9 * a * s)
    knee = rig.flex_axis("lowerleg01.L", "foot.L", toward=(0, 0, -1))
    _set(rot, rig, "lowerleg01.L", knee, 1.0 * a * s)
    _set(rot, rig, "upperleg01.R", hip * np.array([-1, 1, 1]), -0.4 * a * s)
    arm = rig.flex_axis("upperarm01.R", "lowerarm01.R")
    _set(rot, rig, "upperarm01.R", arm, 1.6 * a * s)
    _set(rot, rig, "spine02", np.array([0, 1.0, 0]), 0.3 * a * s)


BODY_MOTIONS: dict[str, Callable] = {
    "walk": walk, "squat": squat, "arm_raise": arm_raise, "torso_twist": torso_twist,
    "kick": kick, "lunge_reach": lunge_reach,
}  # fmt: skip

# ---- hand gestures: per-finger curl in [0, 1] (thumb, index, middle, ring, pinky), spread -----
GESTURES: dict[str, tuple[tuple[float, ...], float]] = {
    "flat": ((0, 0, 0, 0, 0), 0.0),
    "fist": ((0.8, 1, 1, 1, 1), 0.0),
    "spread": ((0, 0, 0, 0, 0), 1.0),
    "grasp": ((0.5, 0.55, 0.6, 0.6, 0.6), 0.2),
    "point": ((0.7, 0, 1, 1, 1), 0.0),
    "count_two": ((0.8, 0, 0, 1, 1), 0.5),
    "count_three": ((0.8, 0, 0, 0, 1), 0.3),
    "thumbs_up": ((0, 1, 1, 1, 1), 0.0),
}

_FINGERS = ("finger1", "finger2", "finger3", "finger4", "finger5")


def apply_gesture(rig: Rig, rot: np.ndarray, side: str, curls, spread: float) -> None:
    palm = rig.palm_normal(side)
    for f, (finger, curl) in enumerate(zip(_FINGERS, curls, strict=True)):
        if spread and f > 0:  # abduct fingers away from the middle one about the palm normal
            sgn = (f - 2.5) * (1 if side == "L" else -1)
            _set(rot, rig, f"{finger}-1.{side}", palm, 0.12 * spread * sgn)
        for k in (1, 2, 3):
            joint = f"{finger}-{k}.{side}"
            child = f"{finger}-{k + 1}.{side}" if k < 3 else None
            tip = rig.j(child) if child else 2 * rig.j(joint) - rig.j(f"{finger}-{k - 1}.{side}")
            d = _unit(tip - rig.j(joint))
            axis = _unit(np.cross(d, palm))
            limit = (0.5, 0.5, 0.4)[k - 1] if f == 0 else (1.3, 1.5, 1.0)[k - 1]
            _set(rot, rig, joint, axis, limit * curl)


# ---- facial expressions: facial actions (52 ARKit) + jaw opening --------------------------
EXPRESSIONS: dict[str, tuple[dict[str, float], float]] = {
    "neutral": ({}, 0.0),
    "smile": ({"mouthSmileLeft": 0.9, "mouthSmileRight": 0.9, "cheekSquintLeft": 0.4,
               "cheekSquintRight": 0.4}, 0.0),
    "open_mouth": ({"mouthFunnel": 0.2}, 0.35),
    "blink": ({"eyeBlinkLeft": 1.0, "eyeBlinkRight": 1.0}, 0.0),
    "frown": ({"browDownLeft": 0.8, "browDownRight": 0.8, "mouthFrownLeft": 0.8,
               "mouthFrownRight": 0.8}, 0.0),
    "surprise": ({"browInnerUp": 0.9, "browOuterUpLeft": 0.7, "browOuterUpRight": 0.7,
                  "eyeWideLeft": 0.8, "eyeWideRight": 0.8}, 0.3),
    "pucker": ({"mouthPucker": 1.0, "cheekPuff": 0.5}, 0.0),
}  # fmt: skip


@dataclass(frozen=True)
class TakeSpec:
    body: str
    gestures: tuple[str, str]  # left hand sequence start → end
    expressions: tuple[str, str]
    amplitude: float


#: Train takes: body motions, gestures and expressions of the training set.
TRAIN_PROGRAM = (
    TakeSpec("walk", ("flat", "fist"), ("neutral", "smile"), 1.0),
    TakeSpec("squat", ("spread", "grasp"), ("blink", "open_mouth"), 0.9),
    TakeSpec("arm_raise", ("fist", "spread"), ("smile", "blink"), 1.0),
    TakeSpec("torso_twist", ("grasp", "flat"), ("open_mouth", "neutral"), 1.0),
)
#: Test takes: unseen body motions, gestures (point, counting, thumbs up) and expressions.
TEST_PROGRAM = (
    TakeSpec("kick", ("point", "count_two"), ("frown", "surprise"), 1.0),
    TakeSpec("lunge_reach", ("count_three", "thumbs_up"), ("surprise", "pucker"), 1.0),
    TakeSpec("kick", ("thumbs_up", "point"), ("pucker", "frown"), 0.8),
)


def take_poses(rig: Rig, spec: TakeSpec, frames: int, seed: int) -> list[Pose]:
    """Frame-by-frame poses of one take: one body-motion cycle, gestures and expressions
    blending from the first to the second entry (right hand mirrors the left with a lag)."""
    rng = np.random.default_rng(seed)
    phase0 = rng.uniform(0, 0.1)
    labels = rig.body.expression_labels
    poses = []
    for i in range(frames):
        t = i / max(frames - 1, 1)
        rot = np.zeros((len(rig.names), 3))
        BODY_MOTIONS[spec.body](rig, rot, phase0 + t, spec.amplitude)
        blend = 0.5 - 0.5 * math.cos(math.pi * t)
        for side, b in (("L", blend), ("R", min(1.0, blend * 1.3))):
            (c0, s0), (c1, s1) = GESTURES[spec.gestures[0]], GESTURES[spec.gestures[1]]
            curls = [(1 - b) * x + b * y for x, y in zip(c0, c1, strict=True)]
            apply_gesture(rig, rot, side, curls, (1 - b) * s0 + b * s1)
        expr = np.zeros(len(labels))
        jaw = 0.0
        for name, w in ((spec.expressions[0], 1 - blend), (spec.expressions[1], blend)):
            actions, jaw_open = EXPRESSIONS[name]
            for k, v in actions.items():
                expr[labels.index(k)] += w * v
            jaw += w * jaw_open
        _set(rot, rig, "jaw", np.array([1.0, 0, 0]), jaw)
        transl = np.array([0.0, 0.0, 0.0])
        if spec.body == "walk":
            transl[2] = 0.3 * t
        poses.append(Pose(rot, np.clip(expr, 0, 1), transl))
    return poses


def poses_to_params(body: AnnyBody, poses: list[Pose]) -> BodyParams:
    rot = torch.from_numpy(np.stack([p.rotations for p in poses])).float()
    expression = torch.from_numpy(np.stack([p.expression for p in poses])).float()
    transl = torch.from_numpy(np.stack([p.transl for p in poses])).float()
    return params_from_rotations(body, rot, transl, expression)
