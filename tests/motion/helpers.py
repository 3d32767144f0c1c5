"""Build BVH / npz / CSV motion files from known Anny motions (no downloaded data).

The BVH writer here is independent of xavatar's (scipy's Euler angles, its own text layout), so
that the reader is checked against something it did not produce itself.
"""

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from xavatar.body.lbs import axis_angle_to_matrix

# (BVH name, Anny bone, BVH parent name)
MIXAMO = [
    ("Hips", "root", None), ("Spine", "spine04", "Hips"), ("Spine1", "spine02", "Spine"),
    ("Spine2", "spine01", "Spine1"), ("Neck", "neck01", "Spine2"), ("Head", "head", "Neck"),
    *[x for s, a in (("Left", "L"), ("Right", "R")) for x in [
        (f"{s}Shoulder", f"clavicle.{a}", "Spine2"), (f"{s}Arm", f"upperarm01.{a}", f"{s}Shoulder"),
        (f"{s}ForeArm", f"lowerarm01.{a}", f"{s}Arm"), (f"{s}Hand", f"wrist.{a}", f"{s}ForeArm"),
        *[(f"{s}Hand{f}{k}", f"finger{n}-{k}.{a}", f"{s}Hand" if k == 1 else f"{s}Hand{f}{k - 1}")
          for f, n in (("Thumb", 1), ("Index", 2), ("Middle", 3), ("Ring", 4), ("Pinky", 5))
          for k in (1, 2, 3)],
        (f"{s}UpLeg", f"upperleg01.{a}", "Hips"), (f"{s}Leg", f"lowerleg01.{a}", f"{s}UpLeg"),
        (f"{s}Foot", f"foot.{a}", f"{s}Leg"), (f"{s}ToeBase", f"toe3-1.{a}", f"{s}Foot"),
    ]],
]  # fmt: skip
CMU = [
    ("Hips", "root", None), ("LowerBack", "spine05", "Hips"), ("Spine", "spine02", "LowerBack"),
    ("Spine1", "spine01", "Spine"), ("Neck", "neck01", "Spine1"), ("Neck1", "neck02", "Neck"),
    ("Head", "head", "Neck1"),
    *[x for s, a in (("Left", "L"), ("Right", "R")) for x in [
        (f"{a}HipJoint", f"pelvis.{a}", "Hips"), (f"{s}UpLeg", f"upperleg01.{a}", f"{a}HipJoint"),
        (f"{s}Leg", f"lowerleg01.{a}", f"{s}UpLeg"), (f"{s}Foot", f"foot.{a}", f"{s}Leg"),
        (f"{s}ToeBase", f"toe3-1.{a}", f"{s}Foot"),
        (f"{s}Shoulder", f"clavicle.{a}", "Spine1"), (f"{s}Arm", f"upperarm01.{a}", f"{s}Shoulder"),
        (f"{s}ForeArm", f"lowerarm01.{a}", f"{s}Arm"), (f"{s}Hand", f"wrist.{a}", f"{s}ForeArm"),
        (f"{s}FingerBase", f"metacarpal1.{a}", f"{s}Hand"),
        (f"{s}HandIndex1", f"finger2-1.{a}", f"{s}FingerBase"),
        (f"{a}Thumb", f"finger1-1.{a}", f"{s}Hand"),
    ]],
]  # fmt: skip


def smooth_anny_motion(body, bones: list[str], frames: int, fps: float, seed: int = 0):
    """BodyParams with smooth random rotations on ``bones`` only (others at rest) and a
    walking root path, plus the global rotations (T, J, 3, 3) of every bone."""
    gen = np.random.default_rng(seed)
    t = np.arange(frames) / fps
    aa = torch.zeros(frames, body.num_bones, 3)
    for b in bones:
        i = body.bone_names.index(b)
        amp = gen.normal(0, 0.35, 3)
        freq = gen.uniform(0.3, 1.2, 3)
        phase = gen.uniform(0, 6.28, 3)
        aa[:, i] = torch.from_numpy(amp * np.sin(2 * np.pi * freq * t[:, None] + phase)).float()
    aa[:, 0, 1] += torch.from_numpy(0.6 * t).float()  # turning while walking
    from xavatar.motion.kinematics import params_from_rotations

    transl = torch.zeros(frames, 3)
    transl[:, 2] = torch.from_numpy(0.8 * t).float()
    transl[:, 1] = torch.from_numpy(0.03 * np.sin(4 * np.pi * t)).float()
    params = params_from_rotations(body, aa, transl)
    rot = axis_angle_to_matrix(aa).double()
    glob = []
    for j, p in enumerate(body.parents):
        glob.append(rot[:, j] if p < 0 else glob[p] @ rot[:, j])
    return params, torch.stack(glob, 1).numpy()


def walk(body, frames: int, fps: float = 30.0):
    """BodyParams of a walk on any body model (bones by slot): hips, knees, ankles and arms
    swing about the lateral axis, the spine twists, the body turns and moves forward (1.1 m/s);
    the height is left for the caller (transl Y = 0)."""
    from xavatar.motion.kinematics import params_from_rotations
    from xavatar.motion.skeletons import TARGET_BONES

    def bone(slot):
        return body.bone_names.index(
            slot if body.name == "smplx" else TARGET_BONES[body.name][slot][0]
        )

    t = torch.arange(frames) / fps
    w = 2 * np.pi * 0.9  # strides per second
    aa = torch.zeros(frames, body.num_bones, 3)
    for side, phase in (("left", 0.0), ("right", np.pi)):
        aa[:, bone(f"{side}_hip"), 0] = -0.4 * torch.sin(w * t + phase)
        aa[:, bone(f"{side}_knee"), 0] = 0.35 + 0.35 * torch.sin(w * t + phase - 1.2)
        aa[:, bone(f"{side}_ankle"), 0] = -0.15 * torch.sin(w * t + phase + 0.5)
        aa[:, bone(f"{side}_shoulder"), 0] = 0.3 * torch.sin(w * t + phase + np.pi)
    aa[:, bone("spine2"), 1] = 0.1 * torch.sin(w * t)
    aa[:, 0, 1] = 0.3 * t  # turning
    transl = torch.zeros(frames, 3)
    transl[:, 2] = 1.1 * t
    return params_from_rotations(body, aa, transl)


def skeleton_bvh(
    path,
    body,
    params,
    glob: np.ndarray,
    table,
    scale: float = 100.0,
    order: str = "ZXY",
    fps: float = 30.0,
    rest_glob: np.ndarray | None = None,
    world: np.ndarray | None = None,
    prefix: str = "",
) -> None:
    """Write a BVH of skeleton ``table`` driven like the Anny motion.

    ``rest_glob`` (J, 3, 3): global rotations of an Anny pose that is the file's rest pose
    (e.g. a T-pose); ``world`` (3, 3): a rotation applied to the whole file (other facing or up
    axis)."""
    from xavatar.motion.kinematics import rest_joints

    rest = rest_joints(body).numpy()
    idx = {n: body.bone_names.index(b) for n, b, _ in table}
    if rest_glob is None:
        rest_glob = np.broadcast_to(np.eye(3), (body.num_bones, 3, 3))
    world = np.eye(3) if world is None else world
    # rest pose of the file: Anny posed by rest_glob (bones between table joints unrotated)
    pos0 = {}
    for name, _, parent in table:
        if parent is None:
            pos0[name] = rest[idx[name]]
        else:
            p = idx[parent]
            pos0[name] = pos0[parent] + rest_glob[p] @ (rest[idx[name]] - rest[p])
    g = np.einsum("tjab,jcb->tjac", glob, rest_glob)  # G_file = G · G_rest⁻¹
    g = world @ g @ world.T
    lines = ["HIERARCHY"]
    children = {n: [c for c, _, p in table if p == n] for n, _, _ in table}
    names_dfs = []
    rot_ch = " ".join(f"{a}rotation" for a in order)

    def emit(name, depth):
        names_dfs.append(name)
        pad = "  " * depth
        parent = next(p for n, _, p in table if n == name)
        off = pos0[name] if parent is None else pos0[name] - pos0[parent]
        off = world @ off * scale
        kind = "ROOT" if parent is None else "JOINT"
        lines.append(f"{pad}{kind} {prefix}{name}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        ch = f"6 Xposition Yposition Zposition {rot_ch}" if parent is None else f"3 {rot_ch}"
        lines.append(f"{pad}  CHANNELS {ch}")
        for c in children[name]:
            emit(c, depth + 1)
        if not children[name]:
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0 1 0", f"{pad}  }}"])
        lines.append(pad + "}")

    emit(table[0][0], 0)
    parent_of = {n: p for n, _, p in table}
    root = (rest[0] + params.transl.double().numpy()) @ world.T * scale
    lines += ["MOTION", f"Frames: {len(g)}", f"Frame Time: {1 / fps:.10f}"]
    for f in range(len(g)):
        vals = list(root[f] - world @ pos0[table[0][0]] * scale)
        for n in names_dfs:
            p = parent_of[n]
            local = g[f, idx[n]] if p is None else g[f, idx[p]].T @ g[f, idx[n]]
            vals += list(Rotation.from_matrix(local).as_euler(order.upper(), degrees=True))
        lines.append(" ".join(f"{v:.6f}" for v in vals))
    path.write_text("\n".join(lines) + "\n")


def t_pose(body):
    """Global rotations (J, 3, 3) of Anny with the upper arms raised into a T (rotated about
    the axis perpendicular to the arm and the forward direction)."""
    from xavatar.motion.kinematics import rest_joints

    rest = rest_joints(body).numpy()
    glob = np.broadcast_to(np.eye(3), (body.num_bones, 3, 3)).copy()
    for side, sign in (("L", 1), ("R", -1)):
        a, b = (
            body.bone_names.index(f"upperarm01.{side}"),
            body.bone_names.index(f"lowerarm01.{side}"),
        )
        d = rest[b] - rest[a]
        d /= np.linalg.norm(d)
        target = np.array([sign, 0.0, 0.0])
        axis = np.cross(d, target)
        angle = np.arcsin(np.linalg.norm(axis))
        r = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
        stack = [a]
        while stack:  # the arm and everything below it
            k = stack.pop()
            glob[k] = r
            stack += [c for c, p in enumerate(body.parents) if p == k]
    return glob
