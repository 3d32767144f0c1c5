"""The viewer's pose controls as plain data: slider values → :class:`BodyParams` (no viser here).

A control is a named slider (radians, or expression weight) that adds a rotation to one or more
joints.  Rotations are axis-angle in the axes of the rest pose's world frame (the
:class:`BodyParams` convention: metres, +Y up, +Z forward, +X the subject's left), so a control is
a list of (parameter field, joint slot, axis, weight).  Hand axes (curl, spread, thumb) are
derived from the rest-pose joints of each hand, so they mean the same for Anny and SMPL-X.

Slider values are *added* to a base pose (the rest pose, or a motion frame), so with every slider
at zero the viewer shows exactly the motion.
"""

import re
from dataclasses import dataclass, field

import numpy as np
import torch

from xavatar.body.base import BodyModel, BodyParams

X, Y, Z = np.eye(3)


@dataclass(frozen=True)
class Control:
    """One slider: ``value`` × ``axis`` × weight added to each (field, slot) joint rotation."""

    name: str
    group: str
    low: float
    high: float
    joints: tuple[tuple[str, int, tuple[float, float, float]], ...] = ()
    """(BodyParams field, joint slot in that field, axis × weight) per joint."""
    expression: int | None = None
    """Index of an expression coefficient set directly (instead of ``joints``)."""

    @property
    def key(self) -> str:
        """``"group/name"``, the key of its value in :attr:`ControlSet.values`."""
        return f"{self.group}/{self.name}"


@dataclass
class ControlSet:
    """All controls of a body model, in slider order, and their current values."""

    controls: list[Control]
    values: dict[str, float] = field(default_factory=dict)
    """``"group/name"`` → value (missing = 0)."""

    def groups(self) -> dict[str, list[Control]]:
        out: dict[str, list[Control]] = {}
        for c in self.controls:
            out.setdefault(c.group, []).append(c)
        return out

    def reset(self) -> None:
        self.values.clear()

    def apply(self, base: BodyParams) -> BodyParams:
        """``base`` (1 frame) with the current slider values added (a new BodyParams)."""
        p = BodyParams(**{k: None if v is None else v.clone() for k, v in base.as_dict().items()})
        for c in self.controls:
            value = float(self.values.get(c.key, 0.0))
            if value == 0.0:
                continue
            if c.expression is not None:
                p.expression[0, c.expression] += value
                continue
            for name, slot, axis in c.joints:
                target = getattr(p, name)
                target[0, 3 * slot : 3 * slot + 3] += value * target.new_tensor(axis)
        return p


def _pose_slots(body: BodyModel) -> dict[str, tuple[str, int]]:
    """Bone name → (BodyParams field, joint slot) for every posable joint of ``body``."""
    names = body.bone_names
    slots: dict[str, tuple[str, int]] = {names[0]: ("global_orient", 0)}
    if hasattr(body, "body_bones"):  # Anny: explicit index lists
        lists = {"body_pose": body.body_bones, "left_hand_pose": body.left_hand_bones,
                 "right_hand_pose": body.right_hand_bones, "eye_pose": body.eye_bones}  # fmt: skip
        for fld, idx in lists.items():
            slots.update({names[i]: (fld, k) for k, i in enumerate(idx)})
        slots[names[body.jaw_bone]] = ("jaw_pose", 0)
    else:  # SMPL-X joint order: pelvis, 21 body, jaw, eyes, 15 + 15 fingers
        nb, nh = body.n_body, body.n_hand
        slots.update({names[1 + k]: ("body_pose", k) for k in range(nb)})
        slots[names[1 + nb]] = ("jaw_pose", 0)
        slots[names[2 + nb]] = ("eye_pose", 0)
        slots[names[3 + nb]] = ("eye_pose", 1)
        first = 4 + nb
        slots.update({names[first + k]: ("left_hand_pose", k) for k in range(nh)})
        slots.update({names[first + nh + k]: ("right_hand_pose", k) for k in range(nh)})
    return slots


#: Body joints by role, per backend: role → bone names (an angle is split evenly among them).
_ANNY_BODY = {
    "spine": ("spine01", "spine02", "spine03", "spine04", "spine05"),
    "neck": ("neck01", "neck02", "neck03", "head"),
    "shoulder.L": ("upperarm01.L",), "shoulder.R": ("upperarm01.R",),
    "elbow.L": ("lowerarm01.L",), "elbow.R": ("lowerarm01.R",),
    "hip.L": ("upperleg01.L",), "hip.R": ("upperleg01.R",),
    "knee.L": ("lowerleg01.L",), "knee.R": ("lowerleg01.R",),
    "jaw": ("jaw",), "eye.L": ("eye.L",), "eye.R": ("eye.R",),
}  # fmt: skip
_SMPLX_BODY = {
    "spine": ("spine1", "spine2", "spine3"),
    "neck": ("neck", "head"),
    "shoulder.L": ("left_shoulder",), "shoulder.R": ("right_shoulder",),
    "elbow.L": ("left_elbow",), "elbow.R": ("right_elbow",),
    "hip.L": ("left_hip",), "hip.R": ("right_hip",),
    "knee.L": ("left_knee",), "knee.R": ("right_knee",),
    "jaw": ("jaw",), "eye.L": ("left_eye_smplhf",), "eye.R": ("right_eye_smplhf",),
}  # fmt: skip
_SMPLX_FINGERS = ("thumb", "index", "middle", "ring", "pinky")


def finger_of(name: str, side: str) -> tuple[int, int] | None:
    """(finger 1 = thumb … 5 = pinky, segment 1…3) of a finger bone of hand ``side`` ("L"/"R"),
    or None (metacarpals, wrists, other bones)."""
    m = re.fullmatch(rf"finger(\d)-(\d)\.{side}", name)  # Anny
    if m:
        return int(m.group(1)), int(m.group(2))
    prefix = "left_" if side == "L" else "right_"
    m = re.fullmatch(rf"{prefix}({'|'.join(_SMPLX_FINGERS)})(\d)", name)  # SMPL-X
    if m:
        return _SMPLX_FINGERS.index(m.group(1)) + 1, int(m.group(2))
    return None


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-9)


def _hand_axes(body: BodyModel, side: str, joints: np.ndarray) -> dict[str, np.ndarray]:
    """Curl, spread and thumb axes of one hand from its rest-pose joints (world frame)."""
    index = {n: i for i, n in enumerate(body.bone_names)}
    bases = {}
    for name, i in index.items():
        f = finger_of(name, side)
        if f and f[1] == 1:
            bases[f[0]] = joints[i]
        if f and f == (1, 2):
            bases["thumb2"] = joints[i]
    smplx_wrist = "left_wrist" if side == "L" else "right_wrist"
    wrist = joints[index.get(f"wrist.{side}", index.get(smplx_wrist, 0))]
    forward = _unit(bases[3] - wrist)  # towards the middle finger
    lateral = _unit(bases[2] - bases[5])  # pinky → index (thumb side)
    lateral = _unit(lateral - forward * (lateral @ forward))
    palm = np.cross(forward, lateral) * (1.0 if side == "L" else -1.0)  # out of the palm
    thumb_dir = _unit(bases["thumb2"] - bases[1])
    return {"curl": np.cross(forward, palm), "spread": palm,
            "thumb": _unit(np.cross(thumb_dir, palm))}  # fmt: skip


def build_controls(body: BodyModel) -> ControlSet:
    """The slider set of ``body``: body pose per joint group, each hand's curl / spread / thumb,
    and the face (jaw, eyes, every expression coefficient)."""
    slots = _pose_slots(body)
    roles = _ANNY_BODY if body.name == "anny" else _SMPLX_BODY
    controls: list[Control] = []

    def joint_control(name, group, role_axes, low=-1.5, high=1.5):
        joints = []
        for role, axis in role_axes:
            bones = [b for b in roles.get(role, ()) if b in slots]
            for b in bones:
                fld, slot = slots[b]
                a = np.asarray(axis, float) / len(bones)
                joints.append((fld, slot, tuple(float(x) for x in a)))
        if joints:
            controls.append(Control(name, group, low, high, tuple(joints)))

    controls.append(Control("turn", "body", -3.14, 3.14, (("global_orient", 0, tuple(Y)),)))
    joint_control("bend forward", "body", [("spine", X)], -1.0, 1.0)
    joint_control("bend sideways", "body", [("spine", Z)], -1.0, 1.0)
    joint_control("twist", "body", [("spine", Y)], -1.0, 1.0)
    joint_control("nod", "body", [("neck", X)], -1.0, 1.0)
    joint_control("head turn", "body", [("neck", Y)], -1.2, 1.2)
    for side, s in (("L", 1.0), ("R", -1.0)):
        arm = "left arm" if side == "L" else "right arm"
        leg = "left leg" if side == "L" else "right leg"
        joint_control("raise", arm, [(f"shoulder.{side}", s * Z)])
        joint_control("swing forward", arm, [(f"shoulder.{side}", -s * Y)])
        joint_control("elbow bend", arm, [(f"elbow.{side}", -s * Y)], 0.0, 2.5)
        joint_control("lift forward", leg, [(f"hip.{side}", -X)])
        joint_control("spread", leg, [(f"hip.{side}", s * Z)], -0.5, 1.0)
        joint_control("knee bend", leg, [(f"knee.{side}", X)], 0.0, 2.5)
    with torch.no_grad():
        joints = body(body.zero_params(1).to(dtype=body.skinning_weights.dtype)).joints[0]
    joints = joints.cpu().double().numpy()
    for side in ("L", "R"):
        group = "left hand" if side == "L" else "right hand"
        field_name = "left_hand_pose" if side == "L" else "right_hand_pose"
        axes = _hand_axes(body, side, joints)
        curl, spread, thumb = [], [], []
        for b, (fld, slot) in slots.items():
            f = finger_of(b, side) if fld == field_name else None
            if f is None:
                continue
            finger, segment = f
            if finger == 1:
                thumb.append((fld, slot, tuple(axes["thumb"])))
            else:
                curl.append((fld, slot, tuple(axes["curl"])))
                if segment == 1:
                    w = {2: 1.0, 3: 0.3, 4: -0.3, 5: -1.0}[finger]
                    spread.append((fld, slot, tuple(w * axes["spread"])))
        controls.append(Control("curl", group, -0.3, 1.6, tuple(curl)))
        controls.append(Control("spread", group, -0.4, 0.4, tuple(spread)))
        controls.append(Control("thumb", group, -0.5, 1.2, tuple(thumb)))
    joint_control("jaw open", "face", [("jaw", X)], -0.1, 0.5)
    joint_control("eyes left/right", "face", [("eye.L", Y), ("eye.R", Y)], -0.6, 0.6)
    joint_control("eyes up/down", "face", [("eye.L", -X), ("eye.R", -X)], -0.5, 0.5)
    labels = getattr(body, "expression_labels", None) or [
        f"expression {k}" for k in range(body.n_expression)
    ]
    low, high = (0.0, 1.0) if body.name == "anny" else (-3.0, 3.0)
    for k, label in enumerate(labels):
        controls.append(Control(label, "expression", low, high, expression=k))
    return ControlSet([c for c in controls if c.joints or c.expression is not None])
