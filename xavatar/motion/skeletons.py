"""Skeleton families and their joint-name maps (data, not code).

Every source joint name is mapped to a *slot*: the SMPL-X joint names (``pelvis``,
``left_hip``, …, ``left_index1``, …) plus two slots SMPL-X lacks (``lower_back``: CMU's
LowerBack at the hips; ``neck_upper``: CMU's Neck1).  Every target body model maps slots to its
own bones (:data:`TARGET_BONES`).  A source joint without a slot (CMU's LHipJoint, Mixamo's end
sites, roll bones) is not copied; its rotation still reaches its children, because transfer
works with world rotations.
"""

import re

from xavatar.errors import DataError

_FINGERS = ("index", "middle", "pinky", "ring", "thumb")  # the smplx order of each hand

#: SMPL-X joint names (smplx.joint_names.JOINT_NAMES[:55]); the slots of transfer.
SMPLX_JOINTS: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye_smplhf", "right_eye_smplhf",
    *(f"left_{f}{k}" for f in _FINGERS for k in (1, 2, 3)),
    *(f"right_{f}{k}" for f in _FINGERS for k in (1, 2, 3)),
)  # fmt: skip
#: SMPL-H's 52 joints: the 22 body joints and both hands.
SMPLH_JOINTS: tuple[str, ...] = SMPLX_JOINTS[:22] + SMPLX_JOINTS[25:]
SMPLX_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
    *(p for base in (20, 21) for _ in _FINGERS for p in (base, None, None)),
)  # fmt: skip
SMPLX_PARENTS = tuple(
    (i - 1 if p is None else p) for i, p in enumerate(SMPLX_PARENTS)
)  # finger joints 2 and 3 hang off the previous joint
SLOTS: tuple[str, ...] = SMPLX_JOINTS + ("lower_back", "neck_upper")
#: Slots whose joints are fingers (reported separately: their errors are held to 3 mm).
FINGER_SLOTS = frozenset(s for s in SLOTS if any(f in s for f in _FINGERS))


def _sides(table: dict[str, str]) -> dict[str, str]:
    """Expand ``{"{S}UpLeg": "{s}_hip"}`` into Left/Right entries."""
    out = {}
    for name, slot in table.items():
        if "{S}" in name or "{L}" in name:
            for big, small, letter in (("Left", "left", "L"), ("Right", "right", "R")):
                out[name.format(S=big, L=letter)] = slot.format(s=small)
        else:
            out[name] = slot
    return out


_MIXAMO = {
    "Hips": "pelvis", "Spine": "spine1", "Spine1": "spine2", "Spine2": "spine3",
    "Neck": "neck", "Neck1": "neck_upper", "Head": "head",
    "{S}Shoulder": "{s}_collar", "{S}Arm": "{s}_shoulder", "{S}ForeArm": "{s}_elbow",
    "{S}Hand": "{s}_wrist", "{S}UpLeg": "{s}_hip", "{S}Leg": "{s}_knee", "{S}Foot": "{s}_ankle",
    "{S}ToeBase": "{s}_foot",
    **{f"{{S}}Hand{f.capitalize()}{k}": f"{{s}}_{f}{k}" for f in _FINGERS for k in (1, 2, 3)},
}  # fmt: skip
_CMU = {
    "Hips": "pelvis", "LowerBack": "lower_back", "Spine": "spine2", "Spine1": "spine3",
    "Neck": "neck", "Neck1": "neck_upper", "Head": "head",
    "{S}Shoulder": "{s}_collar", "{S}Arm": "{s}_shoulder", "{S}ForeArm": "{s}_elbow",
    "{S}Hand": "{s}_wrist", "{S}HandIndex1": "{s}_index1", "{L}Thumb": "{s}_thumb1",
    "{S}UpLeg": "{s}_hip", "{S}Leg": "{s}_knee", "{S}Foot": "{s}_ankle",
    "{S}ToeBase": "{s}_foot",
}  # fmt: skip
#: Joint names that only the CMU (cgspeed) conversions use.
CMU_MARKERS = frozenset(_sides({"{L}HipJoint": "", "LowerBack": "", "{S}FingerBase": "",
                                "{L}Thumb": ""}))  # fmt: skip
_SMPL_SHORT = {  # "Pelvis", "L_Hip", … as several SMPL → BVH exporters write them
    "Pelvis": "pelvis", "Spine1": "spine1", "Spine2": "spine2", "Spine3": "spine3",
    "Neck": "neck", "Head": "head", "Jaw": "jaw",
    "{L}_Hip": "{s}_hip", "{L}_Knee": "{s}_knee", "{L}_Ankle": "{s}_ankle", "{L}_Foot": "{s}_foot",
    "{L}_Collar": "{s}_collar", "{L}_Shoulder": "{s}_shoulder", "{L}_Elbow": "{s}_elbow",
    "{L}_Wrist": "{s}_wrist",
}  # fmt: skip

#: family → {source joint name: slot}.
FAMILIES: dict[str, dict[str, str]] = {
    "smplx": {n: n for n in SMPLX_JOINTS} | _sides(_SMPL_SHORT),
    "mixamo": _sides(_MIXAMO),
    "cmu": _sides(_CMU),
}
#: Slots a skeleton must have to be transferred at all.
REQUIRED_SLOTS = ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
                  "right_ankle")  # fmt: skip

_ANNY_FINGER = {"thumb": 1, "index": 2, "middle": 3, "ring": 4, "pinky": 5}
#: target body → {slot: its bone(s)}; the first bone is the one whose position the slot names,
#: further bones take the same world rotation (Anny's five toes follow ToeBase).
TARGET_BONES: dict[str, dict[str, tuple[str, ...]]] = {
    "anny": {
        "pelvis": ("root",),
        "lower_back": ("spine05",),
        "spine1": ("spine04",),
        "spine2": ("spine02",),
        "spine3": ("spine01",),
        "neck": ("neck01",),
        "neck_upper": ("neck02",),
        "head": ("head",),
        "jaw": ("jaw",),
        "left_eye_smplhf": ("eye.L",),
        "right_eye_smplhf": ("eye.R",),
        **{
            f"{side}_{slot}": tuple(b.format(s=s) for b in bones)
            for side, s in (("left", "L"), ("right", "R"))
            for slot, bones in {
                "hip": ("upperleg01.{s}",),
                "knee": ("lowerleg01.{s}",),
                "ankle": ("foot.{s}",),
                "foot": ("toe3-1.{s}", "toe1-1.{s}", "toe2-1.{s}", "toe4-1.{s}", "toe5-1.{s}"),
                "collar": ("clavicle.{s}",),
                "shoulder": ("upperarm01.{s}",),
                "elbow": ("lowerarm01.{s}",),
                "wrist": ("wrist.{s}",),
                **{
                    f"{f}{k}": (f"finger{n}-{k}.{{s}}",)
                    for f, n in _ANNY_FINGER.items()
                    for k in (1, 2, 3)
                },
            }.items()
        },
    },  # fmt: skip
    "smplx": {n: (n,) for n in SMPLX_JOINTS},
}
FAMILIES["anny"] = {bones[0]: slot for slot, bones in TARGET_BONES["anny"].items()}
#: For bones with several mapped children: the child slot whose direction aligns rest poses
#: (the others follow), and a second slot pair fixing the roll about that direction.
MAIN_CHILD = {
    "pelvis": None, "spine3": "neck",
    "left_wrist": "left_middle1", "right_wrist": "right_middle1",
}  # fmt: skip
ROLL_PAIR = {
    "left_wrist": ("left_index1", "left_pinky1"), "right_wrist": ("right_index1", "right_pinky1"),
}  # fmt: skip


def normalise_name(name: str) -> str:
    """Drop namespace prefixes: ``mixamorig:Hips`` → ``Hips``, ``Root|Hips`` → ``Hips``."""
    return re.split(r"[:|]", name)[-1]


def recognise(names: list[str], target: str | None = None) -> tuple[str, dict[int, str]]:
    """The skeleton family of joint ``names`` and {joint index: slot}.

    ``target``: the body model being driven — a file written from that model (its own bone
    names, e.g. an exported Anny BVH) is recognised as family ``target`` and mapped bone for
    bone (slot = bone name).  Raises a one-line :class:`DataError` listing what was recognised
    when the core joints (hips, knees, ankles, pelvis) are not all found.
    """
    clean = [normalise_name(n) for n in names]
    if target in TARGET_BONES and target != "smplx":
        own = {b for bones in TARGET_BONES[target].values() for b in bones}
        if {"root", "upperleg01.L", "lowerleg01.L", "foot.L"} <= set(clean) & own:
            return target, {i: n for i, n in enumerate(clean)}
    best, best_map = None, {}
    for family, table in FAMILIES.items():
        if family == "mixamo" and CMU_MARKERS & set(clean):
            continue  # LowerBack / LHipJoint / LThumb: CMU, whose Spine means something else
        mapping: dict[int, str] = {}
        for i, n in enumerate(clean):
            if n in table and table[n] not in mapping.values():
                mapping[i] = table[n]
        if len(mapping) > len(best_map):
            best, best_map = family, mapping
    missing = [s for s in REQUIRED_SLOTS if s not in best_map.values()]
    if missing or best is None:
        found = ", ".join(f"{names[i]}→{s}" for i, s in sorted(best_map.items())) or "nothing"
        raise DataError(
            f"unknown skeleton: recognised {found} (as {best or 'no family'}), but not "
            f"{', '.join(missing)}; known families: CMU (cgspeed), Mixamo/MotionBuilder, "
            "SMPL-X/SMPL-H joint names, xavatar's own Anny export"
        )
    return best, best_map
