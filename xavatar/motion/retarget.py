"""Rotation transfer through the kinematic tree: any source skeleton → Anny or SMPL-X.

Steps (all frames at once, float64):

1. **Axes.** The source's up axis (pelvis → head at rest, snapped to the nearest coordinate
   axis) and its left axis (right hip → left hip, snapped) are turned into ours (Y up, +X the
   subject's left, so +Z forward): the rest pose's facing becomes +Z.
2. **Rest alignment.** Per mapped bone, a rotation Q taking the target's rest bone direction
   (to its main mapped child) onto the source's — the target's A-pose arms onto a T-pose, say;
   hands also align their roll (index → pinky knuckles).  Bones without a mapped child keep
   their parent's Q; the pelvis keeps Q = I (both rests stand upright, facing +Z).
3. **World rotations.** A mapped target bone takes G_t = G_s · Q (the source's world rotation
   of its joint); unmapped target bones (twist bones, metacarpals, toes without a source) keep
   their local rest rotation (G = G_parent); local rotations are R = G_parent⁻¹ G.
4. **Root path.** The source's hip centre (mean of the two hip joints) is scaled by the ratio of
   the target's leg length (hip → knee → ankle) to the source's, which also converts the
   file's units, and the target's hip centre is put there.
5. **Floor.** A source whose skeleton is only approximate (AMASS without the SMPL-X files: the
   bone lengths are a template's, so the scaled hip height does not match the target's legs)
   names the height of the floor it stands on (:attr:`SourceMotion.floor`); the whole motion
   is then moved up or down so that the target's soles are on it in the frames it stands in
   (:func:`floor_level`).
"""

from dataclasses import dataclass, field

import numpy as np
import torch

from xavatar.body.base import BodyModel, BodyParams
from xavatar.errors import DataError
from xavatar.fitting.poser import Poser
from xavatar.motion.kinematics import (
    body_rotations,
    forward_kinematics,
    forward_kinematics_reference,
    params_from_rotations,
    rest_joints,
    to_axis_angle,
)
from xavatar.motion.skeletons import FINGER_SLOTS, MAIN_CHILD, ROLL_PAIR, TARGET_BONES, recognise


@dataclass
class SourceMotion:
    """A skeleton motion in its own units and axes (T frames, J joints).

    names, parents; rest (J, 3) rest joint positions; rotations (T, J, 3, 3) local rotations in
    rest world axes; root (T, 3) root joint positions; fps; notes for the report; floor: the
    height (in our Y-up axes, source units) of the floor the source stands on when its rest
    skeleton is approximate (None: trust the skeleton).
    """

    names: list[str]
    parents: list[int]
    rest: np.ndarray
    rotations: np.ndarray
    root: np.ndarray
    fps: float
    notes: list[str] = field(default_factory=list)
    source: str = ""
    floor: float | None = None


def _snap(v: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    k = int(np.argmax(np.abs(v)))
    out[k] = np.sign(v[k]) or 1.0
    return out


def source_axes(rest: np.ndarray, slots: dict[str, int]) -> np.ndarray:
    """Rotation C (3, 3) taking source axes to ours (Y up, +X left, +Z forward)."""
    hip_c = 0.5 * (rest[slots["left_hip"]] + rest[slots["right_hip"]])
    top = next((slots[s] for s in ("head", "neck", "spine3", "spine2") if s in slots), None)
    if top is not None:
        up = _snap(rest[top] - hip_c)
    else:  # legs only: up is from the ankles to the hips
        up = _snap(hip_c - 0.5 * (rest[slots["left_ankle"]] + rest[slots["right_ankle"]]))
    lateral = rest[slots["left_hip"]] - rest[slots["right_hip"]]
    lateral = lateral - up * (lateral @ up)
    if np.linalg.norm(lateral) < 1e-9:
        raise DataError("the source's hips coincide; cannot tell left from right")
    left = _snap(lateral)
    forward = np.cross(left, up)
    src = np.stack([left, up, forward])  # rows: source vectors that become X, Y, Z
    return src


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction a onto direction b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-9:  # opposite: any perpendicular axis
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _frame(primary: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    x = primary / np.linalg.norm(primary)
    y = secondary - x * (x @ secondary)
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], 1)


@dataclass
class Mapping:
    """Which source joint drives which target bone(s)."""

    family: str
    pairs: list[tuple[int, int, str]]  # (source joint, target bone, slot)
    extra: dict[int, int]  # further target bone → primary target bone (same world rotation)
    unmapped_source: list[str]
    rest_bones: list[str]  # target bones that keep their rest rotation


def build_mapping(source: SourceMotion, body: BodyModel) -> Mapping:
    family, slots = recognise(source.names, target=body.name)
    index = {n: i for i, n in enumerate(body.bone_names)}
    if family == body.name:  # the model's own skeleton: bone for bone
        pairs = [(i, index[n], n) for i, n in slots.items() if n in index]
        table = {}
    else:
        table = TARGET_BONES[body.name]
        pairs = [(i, index[table[s][0]], s) for i, s in slots.items() if s in table]
    extra = {}
    for _, t, s in pairs:
        for b in table.get(s, ())[1:]:
            extra[index[b]] = t
    used = {i for i, _, _ in pairs}
    driven = {t for _, t, _ in pairs} | set(extra)
    return Mapping(
        family,
        pairs,
        extra,
        [source.names[i] for i in range(len(source.names)) if i not in used],
        [body.bone_names[b] for b in range(body.num_bones) if b not in driven and b != 0],
    )


def _descendant_pairs(parents: list[int], pairs_by_bone: dict[int, int]) -> dict[int, list[int]]:
    """For each mapped target bone, its nearest mapped descendants."""
    near: dict[int, list[int]] = {b: [] for b in pairs_by_bone}
    for b in pairs_by_bone:
        p = parents[b]
        while p >= 0 and p not in pairs_by_bone:
            p = parents[p]
        if p >= 0:
            near[p].append(b)
    return near


def retarget(
    source: SourceMotion, body: BodyModel, mapping: Mapping | None = None, reference: bool = False
) -> tuple[BodyParams, dict]:
    """Transfer ``source`` onto ``body`` (its shape as built); returns BodyParams (T frames,
    zero expression) and a report (family, mapped joints, scale, per-joint errors in mm).

    ``reference``: compute every frame and joint one at a time in numpy (the slow, obviously
    correct path that tests and benchmarks compare the batched one against)."""
    mapping = mapping or build_mapping(source, body)
    slots = {s: i for i, _, s in mapping.pairs}
    if mapping.family == body.name:
        slot_of_bone = {t: body.bone_names[t] for _, t, _ in mapping.pairs}
        slots = _own_slots(body, slots)
    else:
        slot_of_bone = {t: s for _, t, s in mapping.pairs}
    c = source_axes(source.rest, slots)
    rest_s = source.rest @ c.T
    rot_s = torch.from_numpy(c @ source.rotations @ c.T)
    root_s = torch.from_numpy(source.root @ c.T)
    if reference:
        g, p = forward_kinematics_reference(rot_s.numpy(), rest_s, source.parents, root_s.numpy())
        glob_s, pos_s = torch.from_numpy(g), torch.from_numpy(p)
    else:
        glob_s, pos_s = forward_kinematics(rot_s, torch.from_numpy(rest_s), source.parents, root_s)
    rest_t = rest_joints(body).numpy()
    src_of = {t: s for s, t, _ in mapping.pairs}
    bone_of_slot = {s: t for t, s in slot_of_bone.items()}
    near = _descendant_pairs(body.parents, src_of)

    # 2. rest alignment
    q = {}
    for t in range(body.num_bones):  # parents come first
        if t not in src_of:
            continue
        s = src_of[t]
        anc = body.parents[t]
        while anc >= 0 and anc not in src_of:
            anc = body.parents[anc]
        inherited = q.get(anc, np.eye(3))
        slot = slot_of_bone[t]
        kids = near[t]
        if slot in MAIN_CHILD:
            main = MAIN_CHILD[slot]
            kids = [bone_of_slot[main]] if main in bone_of_slot else []
        if slot == "pelvis" or (slot in MAIN_CHILD and MAIN_CHILD[slot] is None):
            q[t] = np.eye(3)
            continue
        if len(kids) != 1:
            q[t] = inherited
            continue
        k = kids[0]
        d_t = rest_t[k] - rest_t[t]
        d_s = rest_s[src_of[k]] - rest_s[s]
        if np.linalg.norm(d_t) < 1e-6 or np.linalg.norm(d_s) < 1e-9:
            q[t] = inherited
            continue
        pair = ROLL_PAIR.get(slot)
        if pair and all(p in bone_of_slot for p in pair):
            a, b = (bone_of_slot[p] for p in pair)
            r_t = rest_t[b] - rest_t[a]
            r_s = rest_s[src_of[b]] - rest_s[src_of[a]]
            q[t] = _frame(d_s, r_s) @ _frame(d_t, r_t).T
        else:
            q[t] = _align(d_t, d_s)

    # 3. world rotations of the target
    if reference:
        return _retarget_reference(source, body, mapping, q, src_of, glob_s.numpy(),
                                   pos_s.numpy(), rest_s, rest_t, slots)  # fmt: skip
    n_frames = rot_s.shape[0]
    eye = torch.eye(3, dtype=torch.float64).expand(n_frames, 3, 3)
    glob_t: list[torch.Tensor] = []
    local_t: list[torch.Tensor] = []
    for t, p in enumerate(body.parents):
        parent = glob_t[p] if p >= 0 else eye
        if t in src_of:
            g = glob_s[:, src_of[t]] @ torch.from_numpy(q[t])
        elif t in mapping.extra:
            primary = mapping.extra[t]
            g = glob_s[:, src_of[primary]] @ torch.from_numpy(q[primary])
        else:
            g = parent
        glob_t.append(g)
        local_t.append(parent.transpose(-1, -2) @ g)
    local = torch.stack(local_t, 1)

    # 4. root path: put the target's hip centre at the scaled source hip centre
    slots_t = _target_slots(body)
    ratio = _leg_length(rest_t, slots_t) / _leg_length(rest_s, slots)
    hips_s = 0.5 * (pos_s[:, slots["left_hip"]] + pos_s[:, slots["right_hip"]])
    rest_tt = torch.from_numpy(rest_t)
    _, at_origin = forward_kinematics(local, rest_tt, body.parents, torch.zeros_like(hips_s))
    hip_t = 0.5 * (at_origin[:, slots_t["left_hip"]] + at_origin[:, slots_t["right_hip"]])
    root_t = ratio * hips_s - hip_t
    transl = root_t - rest_tt[0]

    rotations = to_axis_angle(local).float()
    shift = 0.0
    if source.floor is not None:  # 5. the soles of the standing frames onto the floor
        low = sole_heights(body, rotations, transl.float()).min(1).values
        shift = ratio * source.floor - floor_level(low)
        transl[:, 1] += shift
        root_t[:, 1] += shift
    params = params_from_rotations(body, rotations, transl.float())
    # report: joint errors against the scaled source positions
    pos_t = at_origin + root_t[:, None]
    errors = {}
    for s, t, _ in mapping.pairs:
        e = (pos_t[:, t] - ratio * pos_s[:, s]).norm(dim=-1) * 1000
        errors[source.names[s]] = round(float(e.mean()), 2)
    report = {
        "family": mapping.family,
        "source_joints": len(source.names),
        "mapped": {source.names[s]: body.bone_names[t] for s, t, _ in mapping.pairs},
        "unmapped_source_joints": mapping.unmapped_source,
        "target_bones_at_rest": mapping.rest_bones,
        "scale": ratio,
        "source_axes": c.tolist(),
        "joint_error_mm": errors,
        "notes": source.notes,
    }
    if source.floor is not None:
        report["floor"] = {"height_m": ratio * source.floor, "shift_m": round(shift, 4)}
    report["source_positions"] = ratio * pos_s  # for checks; dropped before writing JSON
    report["target_positions"] = pos_t
    report["pairs"] = mapping.pairs
    return params, report


def _retarget_reference(source, body, mapping, q, src_of, glob_s, pos_s, rest_s, rest_t, slots):
    """Steps 3–4 of :func:`retarget`, one frame and one bone at a time."""
    slots_t = _target_slots(body)
    ratio = _leg_length(rest_t, slots_t) / _leg_length(rest_s, slots)
    n, j = glob_s.shape[0], body.num_bones
    local = np.zeros((n, j, 3, 3))
    transl = np.zeros((n, 3))
    for f in range(n):
        glob = np.zeros((j, 3, 3))
        for t, p in enumerate(body.parents):
            parent = glob[p] if p >= 0 else np.eye(3)
            if t in src_of:
                glob[t] = glob_s[f, src_of[t]] @ q[t]
            elif t in mapping.extra:
                glob[t] = glob_s[f, src_of[mapping.extra[t]]] @ q[mapping.extra[t]]
            else:
                glob[t] = parent
            local[f, t] = parent.T @ glob[t]
        _, pos = forward_kinematics_reference(local[f : f + 1], rest_t, body.parents,
                                              np.zeros((1, 3)))  # fmt: skip
        hip_t = 0.5 * (pos[0, slots_t["left_hip"]] + pos[0, slots_t["right_hip"]])
        hip_s = 0.5 * (pos_s[f, slots["left_hip"]] + pos_s[f, slots["right_hip"]])
        transl[f] = ratio * hip_s - hip_t - rest_t[0]
    aa = to_axis_angle(torch.from_numpy(local)).float()
    return params_from_rotations(body, aa, torch.from_numpy(transl).float()), {"scale": ratio}


#: Frames whose lowest sole is within this of the sequence's lowest (m) count as standing.
STANDING_BAND = 0.03


def floor_level(lowest: torch.Tensor) -> float:
    """The floor height implied by the per-frame lowest sole heights (T,) of a body whose
    skeleton is approximate: the median over the frames it stands in (those within
    :data:`STANDING_BAND` of the lowest), so that its per-frame error (a few cm, from bone
    lengths and rest directions) spreads above and below the floor instead of all above."""
    standing = lowest[lowest <= lowest.min() + STANDING_BAND]
    return float(standing.median())


def sole_heights(body: BodyModel, rotations: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
    """Height (Y) of the lowest skin point of each foot (T, 2: left, right) of ``body`` posed by
    absolute rotations (T, J, 3) and translation (T, 3): the vertices skinned mostly to the
    ankle bone or below it, posed by :class:`~xavatar.fitting.poser.Poser`."""
    bones = _target_slots(body)
    below = {b: {b} for b in range(body.num_bones)}
    for j in range(body.num_bones - 1, 0, -1):  # parents come first: gather bottom-up
        below[body.parents[j]] |= below[j]
    owner = body.skinning_weights.argmax(1)
    feet = []
    for side in ("left", "right"):
        mine = torch.tensor(sorted(below[bones[f"{side}_ankle"]]))
        feet.append(torch.nonzero(torch.isin(owner, mine)).flatten())
    poser = Poser(body, expressions=False)
    with torch.no_grad():
        v, _ = poser(rotations, transl, vertices=torch.cat(feet))
    left = v[:, : len(feet[0]), 1].min(1).values
    return torch.stack([left, v[:, len(feet[0]) :, 1].min(1).values], 1)


def _own_slots(body: BodyModel, bone_slots: dict[str, int]) -> dict[str, int]:
    """Standard slot names for a source that uses ``body``'s own bone names."""
    if body.name == "smplx":
        return bone_slots
    table = TARGET_BONES[body.name]
    return {s: bone_slots[b[0]] for s, b in table.items() if b[0] in bone_slots}


def _target_slots(body: BodyModel) -> dict[str, int]:
    index = {n: i for i, n in enumerate(body.bone_names)}
    return {s: index[b[0]] for s, b in TARGET_BONES[body.name].items()}


def _leg_length(rest: np.ndarray, slots: dict[str, int]) -> float:
    total = 0.0
    for side in ("left", "right"):
        h, k, a = (rest[slots[f"{side}_{j}"]] for j in ("hip", "knee", "ankle"))
        total += np.linalg.norm(k - h) + np.linalg.norm(a - k)
    if total <= 0:
        raise DataError("the source's legs have zero length")
    return total / 2


def finger_error_split(report: dict) -> tuple[float, float]:
    """Mean joint error (mm) over body joints and over finger joints of a retarget report."""
    body_e, finger_e = [], []
    for s, t, slot in report["pairs"]:
        e = (report["target_positions"][:, t] - report["source_positions"][:, s]).norm(dim=-1)
        (finger_e if slot in FINGER_SLOTS or "finger" in slot else body_e).append(e)
    mean = [float(torch.cat(x).mean() * 1000) if x else 0.0 for x in (body_e, finger_e)]
    return mean[0], mean[1]


__all__ = ["SourceMotion", "build_mapping", "body_rotations", "retarget"]
