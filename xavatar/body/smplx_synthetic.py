"""A structurally valid, procedurally generated SMPL-X model file (for tests and smoke runs).

The real SMPL-X files are licence-gated and must never be shipped.  This writes an ``.npz``
with every array the ``smplx`` package reads, with SMPL-X's exact sizes (10,475 vertices,
55 joints, 20,908 faces, 10 shape + 10 expression components, 486 pose correctives), built
as a "tube person": a closed-ring tube along every bone of a plausible T-pose skeleton,
skinned to its bone and blended with the parent bone near the joint.  Joints are regressed
exactly (each joint is the centre of the first ring of its tube).  It is a human-like body,
not SMPL-X's: good for checking code paths, transforms, gradients and file handling.
"""

from pathlib import Path

import numpy as np

N_VERTICES = 10475
N_FACES = 20908
N_JOINTS = 55
RING = 8  # vertices per tube ring

# SMPL-X kinematic tree (smplx.joint_names.JOINT_NAMES[:55] order).
SMPLX_PARENTS = [
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
    20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
    21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53,
]  # fmt: skip


def _skeleton() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T-pose joints (55, 3), tube directions (55, 3) and radii (55,), Y-up, +X = left."""
    j = np.zeros((N_JOINTS, 3))
    j[0] = (0, 0, 0)
    for side, s in ((1, 1.0), (2, -1.0)):  # hips, knees, ankles, feet
        j[side] = (0.09 * s, -0.08, 0)
        j[side + 3] = (0.10 * s, -0.48, 0.01)
        j[side + 6] = (0.10 * s, -0.88, -0.01)
        j[side + 9] = (0.10 * s, -0.93, 0.12)
    j[3], j[6], j[9] = (0, 0.10, -0.01), (0, 0.23, 0), (0, 0.36, 0)
    j[12], j[15], j[22] = (0, 0.50, -0.01), (0, 0.60, 0.01), (0, 0.57, 0.05)
    j[23], j[24] = (0.032, 0.66, 0.09), (-0.032, 0.66, 0.09)
    for side, s in ((0, 1.0), (1, -1.0)):
        j[13 + side] = (0.07 * s, 0.44, 0)  # collars
        j[16 + side] = (0.18 * s, 0.44, -0.01)  # shoulders
        j[18 + side] = (0.45 * s, 0.44, -0.02)  # elbows
        j[20 + side] = (0.70 * s, 0.44, -0.01)  # wrists
        base = 25 + 15 * side
        # index, middle, pinky, ring (SMPL-X order), then thumb
        for k, z in enumerate((0.030, 0.008, -0.034, -0.013)):
            for p in range(3):
                j[base + 3 * k + p] = ((0.79 + 0.03 * p) * s, 0.44, z)
        for p in range(3):
            j[base + 12 + p] = ((0.73 + 0.025 * p) * s, 0.43, 0.045 + 0.02 * p)
    children = {i: [c for c, p in enumerate(SMPLX_PARENTS) if p == i] for i in range(N_JOINTS)}
    direction = np.zeros_like(j)
    for i in range(N_JOINTS):
        if children[i] and i not in (0, 9, 15, 20, 21):
            direction[i] = j[children[i][0]] - j[i]
        elif i in (20, 21):  # palm: towards the middle finger
            direction[i] = j[28 if i == 20 else 43] - j[i]
        elif i == 0:
            direction[i] = (0, 0.10, 0)
        elif i == 9:
            direction[i] = j[12] - j[i]
        elif i == 15:
            direction[i] = (0, 0.18, 0)
        else:  # leaves: continue the parent direction (finger tips, toes, jaw, eyes)
            d = j[i] - j[SMPLX_PARENTS[i]]
            direction[i] = d / (np.linalg.norm(d) + 1e-9) * (0.025 if i >= 25 else 0.05)
    radius = np.full(N_JOINTS, 0.06)
    radius[[1, 2, 4, 5]] = (0.08, 0.08, 0.055, 0.055)
    radius[[7, 8, 10, 11]] = 0.045
    radius[[0, 3, 6, 9]] = (0.13, 0.13, 0.14, 0.14)
    radius[[12, 15, 22]] = (0.05, 0.09, 0.04)
    radius[[13, 14, 16, 17, 18, 19]] = (0.05, 0.05, 0.05, 0.05, 0.04, 0.04)
    radius[[20, 21]] = 0.035
    radius[[23, 24]] = 0.012
    radius[25:] = 0.009
    return j, direction, radius


def synthetic_smplx_arrays(seed: int = 0) -> dict[str, np.ndarray]:
    """All arrays of an SMPL-X ``.npz`` model file (float32 / int), deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    joints, direction, radius = _skeleton()
    length = np.linalg.norm(direction, axis=1)
    rings = np.maximum(2, np.round(length / length.sum() * (N_VERTICES // RING - 2 * N_JOINTS)))
    rings = rings.astype(int)
    rings[15] += (N_VERTICES - RING * rings.sum()) // RING  # fill the budget on the head
    remainder = N_VERTICES - RING * rings.sum()

    verts, weights, faces, ring_starts = [], [], [], []
    count = 0
    for i in range(N_JOINTS):
        d = direction[i] / length[i]
        a = np.cross(d, [0, 0, 1.0]) if abs(d[2]) < 0.9 else np.cross(d, [1.0, 0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        ring_starts.append(count)
        for r in range(rings[i]):
            t = r / (rings[i] - 1)
            taper = 1.0 - 0.25 * t
            for k in range(RING):
                phi = 2 * np.pi * k / RING
                verts.append(
                    joints[i]
                    + t * direction[i]
                    + radius[i] * taper * (np.cos(phi) * a + np.sin(phi) * b)
                )
                w = np.zeros(N_JOINTS)
                blend = 0.5 * max(0.0, 1 - t / 0.3) if SMPLX_PARENTS[i] >= 0 else 0.0
                w[i] = 1 - blend
                if blend:
                    w[SMPLX_PARENTS[i]] = blend
                weights.append(w)
            if r:
                for k in range(RING):
                    p0 = count + (r - 1) * RING + k
                    p1 = count + (r - 1) * RING + (k + 1) % RING
                    faces += [(p0, p1, p1 + RING), (p0, p1 + RING, p0 + RING)]
        for end in (0, rings[i] - 1):  # fans close both ends of the tube
            c = count + end * RING
            for k in range(1, RING - 1):
                faces.append((c, c + k + 1, c + k) if end == 0 else (c, c + k, c + k + 1))
        count += RING * rings[i]
    # Remaining vertices: a small closed cap above the head, skinned to the head.
    top = joints[15] + direction[15] + np.array([0, 0.01, 0])
    for k in range(remainder):
        phi = 2 * np.pi * k / max(remainder, 1)
        verts.append(top + 0.03 * np.array([np.cos(phi), 0, np.sin(phi)]))
        w = np.zeros(N_JOINTS)
        w[15] = 1
        weights.append(w)
    for k in range(1, remainder - 1):
        faces.append((count, count + k + 1, count + k))
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) < N_FACES:  # pad with repeats of real faces to SMPL-X's count
        faces = np.concatenate([faces, faces[rng.integers(0, len(faces), N_FACES - len(faces))]])
    faces = faces[:N_FACES]
    v = np.asarray(verts, dtype=np.float32)
    w = np.asarray(weights, dtype=np.float32)
    assert v.shape == (N_VERTICES, 3), v.shape

    regressor = np.zeros((N_JOINTS, N_VERTICES), dtype=np.float32)
    for i, s in enumerate(ring_starts):
        regressor[i, s : s + RING] = 1.0 / RING

    # Smooth, low-frequency shape directions; expression directions only on head/jaw vertices.
    basis = np.concatenate([v, np.ones((N_VERTICES, 1), np.float32)], 1)  # (V, 4)
    shapedirs = np.einsum("vk,kcd->vcd", basis, rng.normal(0, 0.01, (4, 3, 20))).astype(np.float32)
    face_mask = (w[:, [15, 22]].sum(1) > 0.5)[:, None, None].astype(np.float32)
    shapedirs[:, :, 10:] *= face_mask * 0.5
    # Pose correctives: each vertex responds (weakly) to the rotation of its own bone.
    posedirs = np.zeros((N_VERTICES, 3, 9 * (N_JOINTS - 1)), dtype=np.float32)
    own = w.argmax(1)
    for vi in range(N_VERTICES):
        if own[vi] > 0:
            k = 9 * (own[vi] - 1)
            posedirs[vi, :, k : k + 9] = rng.normal(0, 0.002, (3, 9))

    def hand_pca() -> np.ndarray:
        q, _ = np.linalg.qr(rng.normal(size=(45, 45)))
        return q.astype(np.float32)

    kintree = np.array([SMPLX_PARENTS, list(range(N_JOINTS))], dtype=np.int64)
    kintree[0, 0] = 4294967295  # as in the official files
    curl = np.tile([0.0, 0.0, 0.15], 15).astype(np.float32)
    return {
        "v_template": v,
        "f": faces.astype(np.uint32),
        "J_regressor": regressor,
        "weights": w,
        "kintree_table": kintree,
        "shapedirs": shapedirs,
        "posedirs": posedirs,
        "hands_componentsl": hand_pca(),
        "hands_componentsr": hand_pca(),
        "hands_meanl": curl,
        "hands_meanr": -curl,
        "lmk_faces_idx": rng.integers(0, N_FACES, 51).astype(np.int64),
        "lmk_bary_coords": np.full((51, 3), 1 / 3, dtype=np.float32),
        "dynamic_lmk_faces_idx": rng.integers(0, N_FACES, (79, 17)).astype(np.int64),
        "dynamic_lmk_bary_coords": np.full((79, 17, 3), 1 / 3, dtype=np.float32),
    }


def write_synthetic_smplx(directory: str | Path, gender: str = "neutral", seed: int = 0) -> Path:
    """Write ``<directory>/SMPLX_<GENDER>.npz`` and return its path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"SMPLX_{gender.upper()}.npz"
    np.savez(path, **synthetic_smplx_arrays(seed))
    return path
