"""Procedural UV texture atlas for synthetic subjects: skin, patterned clothes, hair, shoes and
face detail (sclera/iris, brows, lips, teeth/mouth), painted in 3D and baked into the UV atlas."""

import numpy as np

from xavatar.body.parts import PartLabel
from xavatar.data.synth.garments import GarmentMasks


def _color_at(p, attrs, joints, palette, rng_phase):
    """Colours (N, 3) float for canonical points p (N, 3) with interpolated vertex attributes."""
    shirt, pants, hair, shoes, eyes_mouth, face = (attrs[:, k] for k in range(6))
    c = np.tile(palette["skin"], (len(p), 1)).astype(np.float32)
    # face detail, positioned relative to the eyes and the jaw
    for side in ("L", "R"):
        e = joints[f"eye.{side}"]
        r = np.linalg.norm((p - e)[:, :2], axis=1)
        front = p[:, 2] > e[2] + 0.005
        eye_zone = (eyes_mouth > 0.5) & front & (r < 0.016)
        c[eye_zone] = palette["sclera"]
        c[eye_zone & (r < 0.007)] = palette["iris"]
        c[eye_zone & (r < 0.0032)] = (20, 15, 15)
        brow = (face > 0.5) & (np.abs(p[:, 0] - e[0]) < 0.02) & (p[:, 1] - e[1] > 0.012) & (
            p[:, 1] - e[1] < 0.02)  # fmt: skip
        c[brow] = palette["hair"]
    mouth_c = joints["mouth"]  # front centre of the mouth opening
    dm = (p - mouth_c) / np.array([0.026, 0.011, 1.0])
    lips = (face > 0.5) & (dm[:, 0] ** 2 + dm[:, 1] ** 2 < 1.0) & (p[:, 2] > mouth_c[2] - 0.025)
    c[lips] = palette["lips"]
    inner = (eyes_mouth > 0.5) & (np.linalg.norm(p[:, :2] - mouth_c[:2], axis=1) < 0.05)
    c[inner] = palette["mouth"]
    teeth = inner & (p[:, 2] > mouth_c[2] - 0.02) & (np.abs(p[:, 1] - mouth_c[1]) > 0.003)
    c[teeth] = palette["teeth"]
    # clothes
    stripes = (np.sin(2 * np.pi * p[:, 1] / 0.045 + rng_phase) > 0.3)[:, None]
    shirt_c = np.where(stripes, palette["shirt_a"], palette["shirt_b"])
    logo = (np.linalg.norm(p[:, :2] - np.array([0.06, 0.30]), axis=1) < 0.035) & (p[:, 2] > 0.05)
    shirt_c[logo] = palette["logo"]
    seam = (np.abs(np.sin(np.arctan2(p[:, 2], p[:, 0] - np.sign(p[:, 0]) * 0.1) * 2)) < 0.08)[
        :, None
    ]
    pants_c = np.where(seam, palette["pants_seam"], palette["pants"])
    strands = 0.85 + 0.15 * np.sin(p[:, 0] * 900 + p[:, 1] * 300)[:, None]
    hair_c = palette["hair"][None] * strands
    for mask, col in (
        (pants, pants_c),
        (shirt, shirt_c),
        (hair, hair_c),
        (shoes, palette["shoes"][None]),
    ):
        m = mask[:, None]
        c = c * (1 - m) + col * m
    return c


def subject_texcoords(body) -> tuple[np.ndarray, np.ndarray]:
    """UV layout of synthetic subjects: Anny's UVs scaled into [0, 0.9]², plus a private
    0.1 × 0.1 island per eyeball in the free strip u > 0.9 (Anny's eyeball UVs overlap other
    regions, so irises could not be painted on them).  → texcoords (T, 2), face indices (F, 3)."""
    tc = body._anny.texture_coordinates.numpy().astype(np.float32) * 0.9
    ftc = body._anny.face_texture_coordinate_indices.numpy().copy()
    v = body.canonical_vertices.numpy()
    faces = body.faces.numpy()
    extra = []
    for k, side in enumerate(("L", "R")):
        e = body.canonical_joints[body.bone_names.index(f"eye.{side}")].numpy()
        ball = np.linalg.norm(v - e, axis=1) < 0.0175
        on = np.isin(faces, np.where(ball)[0]).all(1)
        ids = np.unique(faces[on])
        r = np.linalg.norm(v[ids] - e, axis=1).max()
        uv = np.stack([0.95 + 0.045 * (v[ids, 0] - e[0]) / r,
                       0.05 + 0.1 * k + 0.045 * (v[ids, 1] - e[1]) / r], 1)  # fmt: skip
        lookup = {int(i): len(tc) + sum(len(x) for x in extra) + j for j, i in enumerate(ids)}
        extra.append(uv.astype(np.float32))
        ftc[on] = np.vectorize(lookup.get)(faces[on])
    return np.concatenate([tc, *extra]), ftc


def paint_atlas(
    canonical: np.ndarray,
    faces: np.ndarray,
    texcoords: np.ndarray,
    face_tc: np.ndarray,
    masks: GarmentMasks,
    labels: np.ndarray,
    joints: dict[str, np.ndarray],
    size: int,
    seed: int,
) -> np.ndarray:
    """(size, size, 3) uint8 atlas; row 0 = v = 1.  Every face is sampled densely in 3D, the
    samples are splatted into the atlas, and empty texels are filled by dilation."""
    rng = np.random.default_rng(seed)
    palette = {
        "skin": np.array([224, 172, 140]) * rng.uniform(0.8, 1.05),
        "sclera": (235, 235, 230), "iris": tuple(rng.integers(40, 140, 3)),
        "lips": (180, 80, 85), "mouth": (120, 40, 50), "teeth": (240, 238, 225),
        "hair": np.array(rng.integers(20, 90, 3)), "shirt_a": np.array(rng.integers(100, 255, 3)),
        "shirt_b": np.array(rng.integers(20, 120, 3)), "logo": np.array([250, 220, 40]),
        "pants": np.array([40, 60, 110]), "pants_seam": np.array([200, 170, 90]),
        "shoes": np.array([45, 40, 40]),
    }  # fmt: skip
    palette = {k: np.asarray(v, np.float32) for k, v in palette.items()}
    attrs = np.stack([masks.shirt, masks.pants, masks.hair, masks.shoes,
                      (labels == PartLabel.EYES_MOUTH).astype(np.float32),
                      (labels == PartLabel.FACE).astype(np.float32)], 1)  # fmt: skip
    uv_tri = texcoords[face_tc]  # (F, 3, 2)
    e1, e2 = uv_tri[:, 1] - uv_tri[:, 0], uv_tri[:, 2] - uv_tri[:, 0]
    area_px = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) * size * size
    counts = np.minimum(np.ceil(area_px * 3).astype(int) + 3, 4000)
    face_id = np.repeat(np.arange(len(faces)), counts)
    bary = rng.dirichlet((1, 1, 1), len(face_id)).astype(np.float32)
    p = (canonical[faces[face_id]] * bary[:, :, None]).sum(1)
    a = (attrs[faces[face_id]] * bary[:, :, None]).sum(1)
    uv = (uv_tri[face_id] * bary[:, :, None]).sum(1)
    col = _color_at(p, a, joints, palette, rng.uniform(0, 6.28))
    x = np.clip((uv[:, 0] * size).astype(int), 0, size - 1)
    y = np.clip(((1 - uv[:, 1]) * size).astype(int), 0, size - 1)
    acc = np.zeros((size, size, 3), np.float64)
    cnt = np.zeros((size, size), np.float64)
    np.add.at(acc, (y, x), col)
    np.add.at(cnt, (y, x), 1)
    filled = cnt > 0
    acc[filled] /= cnt[filled, None]
    for _ in range(4):  # dilate into empty texels so bilinear lookups near seams stay clean
        if filled.all():
            break
        grow = np.zeros_like(acc)
        n = np.zeros_like(cnt)
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            sh = np.roll(np.roll(filled, dy, 0), dx, 1)
            grow += np.roll(np.roll(acc * filled[..., None], dy, 0), dx, 1)
            n += sh
        new = ~filled & (n > 0)
        acc[new] = grow[new] / n[new, None]
        filled |= new
    return np.clip(acc, 0, 255).astype(np.uint8)
