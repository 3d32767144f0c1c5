"""Named body parts and bone groups (data, not code).

Part labels follow the numbering of the official X-Avatar label files (0 body, 1 face,
2 left hand, 3 right hand, 4 eyes/mouth), so label arrays are interchangeable with them.

Bone groups drive the part-aware initialisation of the correspondence search: a deformed
point with part label ℓ is initialised from the bones of group G_ℓ only; points without a
label (inference) use ``full``.  Eyes/mouth points use the ``face`` group.
"""

from enum import IntEnum


class PartLabel(IntEnum):
    BODY = 0
    FACE = 1
    LEFT_HAND = 2
    RIGHT_HAND = 3
    EYES_MOUTH = 4


PART_NAMES: dict[PartLabel, str] = {
    PartLabel.BODY: "body",
    PartLabel.FACE: "face",
    PartLabel.LEFT_HAND: "left_hand",
    PartLabel.RIGHT_HAND: "right_hand",
    PartLabel.EYES_MOUTH: "eyes_mouth",
}

#: Bone group used to initialise the correspondence search of points with each part label.
GROUP_OF_PART: dict[PartLabel, str] = {
    PartLabel.BODY: "body",
    PartLabel.FACE: "face",
    PartLabel.LEFT_HAND: "left_hand",
    PartLabel.RIGHT_HAND: "right_hand",
    PartLabel.EYES_MOUTH: "face",
}

BONE_GROUP_NAMES = ("face", "left_hand", "right_hand", "body", "full")

# SMPL-X: exactly the sets of the official X-Avatar deformer (reference/official-xavatar.md §3.3).
# Joint order is smplx.joint_names.JOINT_NAMES[:55].
SMPLX_BONE_GROUPS: dict[str, tuple[int, ...]] = {
    "face": (12, 15, 22),  # neck, head, jaw
    "left_hand": (20, *range(25, 40)),  # left wrist + 15 left finger joints
    "right_hand": (21, *range(40, 55)),  # right wrist + 15 right finger joints
    "body": (0, 1, 2, 4, 5, 16, 17, 18, 19),  # pelvis, hips, knees, shoulders, elbows
    # Inference set (45): pelvis, hips, knees, head and joints 16…54.  The reference's prose says
    # jaw is excluded, but its index list "0, 1, 2, 4, 5, 15, 16…19, 20…54" and its count 45
    # include jaw and eyes (22–24); we follow the list.  Neck (12) is not in it.
    "full": (0, 1, 2, 4, 5, 15, *range(16, 55)),
}

_ANNY_HAND_BONES = [
    "wrist",
    "finger1-1", "finger1-2", "finger1-3",
    "metacarpal1", "finger2-1", "finger2-2", "finger2-3",
    "metacarpal2", "finger3-1", "finger3-2", "finger3-3",
    "metacarpal3", "finger4-1", "finger4-2", "finger4-3",
    "metacarpal4", "finger5-1", "finger5-2", "finger5-3",
]  # fmt: skip

# Anny (jaw rig, 105 bones): the analogue of the SMPL-X sets, by bone name.
#  - face: the bones that carry ≥ 99.5 % of the skinning mass of face and eyes/mouth vertices
#    (checked by tests/body/test_anny.py); unlike SMPL-X, Anny's eyeballs are part of the
#    visible mesh, so the eye bones are included.
#  - hands: wrist + the 19 finger/metacarpal bones of that side (SMPL-X has 15 + wrist).
#  - body: the same nine joints as SMPL-X (pelvis, hips, knees, shoulders, elbows); Anny's
#    twist bones (upperleg02, lowerarm02, …) are reached by Broyden from these starts.
#  - full: body + head + jaw + eyes + both hands, like SMPL-X's list (which has joints 15, 22–24).
ANNY_BONE_GROUPS: dict[str, tuple[str, ...]] = {
    "face": ("neck02", "head", "jaw", "eye.L", "eye.R"),
    "left_hand": tuple(f"{b}.L" for b in _ANNY_HAND_BONES),
    "right_hand": tuple(f"{b}.R" for b in _ANNY_HAND_BONES),
    "body": (
        "root",
        "upperleg01.L",
        "upperleg01.R",
        "lowerleg01.L",
        "lowerleg01.R",
        "upperarm01.L",
        "upperarm01.R",
        "lowerarm01.L",
        "lowerarm01.R",
    ),  # fmt: skip
}
ANNY_BONE_GROUPS["full"] = (
    ANNY_BONE_GROUPS["body"]
    + ("head", "jaw", "eye.L", "eye.R")
    + ANNY_BONE_GROUPS["left_hand"]
    + ANNY_BONE_GROUPS["right_hand"]
)
