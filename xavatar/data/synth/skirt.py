"""A loose skirt for synthetic subjects: a closed solid that bridges the legs, joined to the
clothed body by a boolean union.

Unlike the shirt and trousers (normal offsets of body vertices), the skirt surface spans the
gap between the thighs, so no "body vertex + offset" model can reproduce it — like the loose
garments of real scans.  Per frame the skirt is a tube of rings from just below the waist (a
ring rigid with the pelvis, inside the body) to a hem a little above the knees, closed by caps.
The ring centres follow a quadratic Bézier curve that leaves the pelvis along its up axis and
ends between the knees; each ring below the top is an ellipse big enough to enclose the posed
hips and thighs in its slab plus a margin that grows towards the hem (the flare).  The union is
done with manifold3d directly (not through ``trimesh.boolean.union``, which drops vertex
properties) on UV-carrying vertex properties, so every vertex of the result keeps (or gets
interpolated) texture coordinates, with UV seams still split: body UVs on the body, a painted
"skirt" patch of the atlas strip v > 0.9 (free in the synthetic UV layout) on the skirt.
"""

import numpy as np

from xavatar.body.anny_backend import AnnyBody

RINGS, SEGMENTS = 12, 48
# atlas patch of the skirt fabric (u0, v0, u1, v1), inside the free strip 0.9 < v < 1
PATCH = (0.01, 0.915, 0.89, 0.99)
LINING_UV = (0.945, 0.95)  # caps: a solid lining colour in the free corner u, v > 0.9
LINING_BOX = (0.91, 0.92, 0.98, 0.98)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


class SkirtRig:
    """Per-subject constants of the skirt: joint indices and the body vertices it must cover."""

    def __init__(self, body: AnnyBody) -> None:
        names = body.bone_names
        self.idx = {
            n: names.index(n)
            for n in ("upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "spine04")
        }
        w = body.skinning_weights.numpy()

        def mass(prefixes):
            return w[:, [i for i, n in enumerate(names) if n.startswith(prefixes)]].sum(1)

        # hips, buttocks and thighs: what the skirt has to enclose (arms and hands are not)
        lower = mass(("root", "pelvis", "spine05", "upperleg"))
        self.cover = np.where(lower > 0.5)[0]
        cano = body.canonical_vertices.numpy()
        j = body.canonical_joints.numpy()
        hip_y = 0.5 * (j[self.idx["upperleg01.L"], 1] + j[self.idx["upperleg01.R"], 1])
        self.scale = float(np.ptp(cano[:, 1]) / 1.53)  # body height / that of the mean adult
        # top ring: 90 % of the way up from the hip joints to the waist (spine04)
        self.top_height = 0.9 * float(j[self.idx["spine04"], 1] - hip_y)
        top_y = hip_y + self.top_height
        torso = lower + mass(("spine0",)) > 0.5
        self.waist = np.where((np.abs(cano[:, 1] - top_y) < 0.012 * self.scale) & torso)[0]
        self.hem_at = 0.8  # hem: 80 % of the way from the hip joints to the knees


def _frame(joints: np.ndarray, rig: SkirtRig):
    """Pelvis frame (x right→left hip, y up, z forward) and the hip-joint midpoint."""
    hl, hr = joints[rig.idx["upperleg01.L"]], joints[rig.idx["upperleg01.R"]]
    x = _unit(hl - hr)
    up = joints[rig.idx["spine04"]] - 0.5 * (hl + hr)
    y = _unit(up - (up @ x) * x)
    return x, y, np.cross(x, y), 0.5 * (hl + hr)


def _enclosing(p2: np.ndarray) -> tuple[float, float]:
    """Semi-axes of an axis-aligned ellipse centred at 0 that contains all 2D points p2."""
    a = np.maximum(np.abs(p2).max(0), 0.02)
    s = np.sqrt(((p2 / a) ** 2).sum(1)).max()
    return float(s * a[0]), float(s * a[1])


def skirt_mesh(v: np.ndarray, joints: np.ndarray, rig: SkirtRig, variant: int = 0):
    """Skirt of one frame from the clothed posed body vertices v (V, 3) and posed joints (J, 3).

    → positions (P, 3) float32, triangles (T, 3) over P, uvs (P, 2), and the merge pairs
    (from, to) of property vertices that share a position (UV seam and caps).  Retries
    after a degenerate union use ``variant`` 1, 2, …: rings 3 mm wider each time, turned a
    little, and a hem 2 % higher up the thighs."""
    ease = 0.003 * variant
    x, y, z, hip = _frame(joints, rig)
    top = hip + y * rig.top_height
    # top ring: an ellipse inside the clothed waist (centred on it), so the union hides the cap
    wp = v[rig.waist] - top
    wx, wz = wp @ x, wp @ z
    top = top + z * 0.5 * (wz.max() + wz.min())
    r_top = 0.7 * 0.5 * np.array([np.ptp(wx), np.ptp(wz)])
    knees = [joints[rig.idx[f"lowerleg01.{s}"]] for s in "LR"]
    hips = [joints[rig.idx[f"upperleg01.{s}"]] for s in "LR"]
    at = rig.hem_at - 0.02 * variant
    hem = np.mean([h + at * (k - h) for h, k in zip(hips, knees, strict=True)], 0)
    length = np.linalg.norm(hem - top)
    ctrl = top - y * 0.5 * length
    t = np.linspace(0, 1, RINGS)
    centres = ((1 - t) ** 2)[:, None] * top + (2 * t * (1 - t))[:, None] * ctrl
    centres += (t**2)[:, None] * hem
    tangent = _unit(2 * (1 - t)[:, None] * (ctrl - top) + 2 * t[:, None] * (hem - ctrl))
    normals = -tangent  # ring plane normals, pointing up the skirt
    ax = _unit(x - (normals @ x)[:, None] * normals)
    az = np.cross(ax, normals)
    cover = v[rig.cover]
    spacing = length / (RINGS - 1)
    need = np.tile(r_top, (RINGS, 1))
    for k in range(1, RINGS):
        rel = cover - centres[k]
        d = rel @ normals[k]
        near = (np.abs(d) < 0.75 * spacing) & (np.linalg.norm(rel, axis=1) < 0.45 * rig.scale)
        if near.sum() > 3:
            need[k] = _enclosing(np.stack([rel[near] @ ax[k], rel[near] @ az[k]], 1))
            need[k] += (0.015 + 0.02 * t[k]) * rig.scale  # a few cm of ease, flaring
    # ring 1 already encloses the body, so the skirt leaves it right below the (hidden) top
    # ring, above the gluteal cleft where the clothed body surface may self-intersect; below,
    # an A-line from ring 1 to the hem, pushed out where the hips need more room
    a_line = ((t - t[1]) / (1 - t[1]))[:, None]
    radii = np.maximum(need, (1 - a_line) * need[1] + a_line * need[-1]) + ease
    radii[0] = r_top
    radii[1:] = np.maximum.accumulate(radii[1:], axis=0)
    ang = np.linspace(0, 2 * np.pi, SEGMENTS + 1)  # last column duplicates the first (UV seam)
    # keep ring vertices off the body's symmetry plane, where skirt edges would run along
    # midline body edges (degenerate intersections)
    phase = (0.37 + 0.29 * variant) * 2 * np.pi / SEGMENTS
    cs, sn = np.cos(ang + phase), np.sin(ang + phase)
    ring = (
        centres[:, None]
        + (radii[:, 0:1] * cs)[..., None] * ax[:, None]
        + (radii[:, 1:2] * sn)[..., None] * az[:, None]
    )  # (RINGS, S+1, 3)
    n = SEGMENTS + 1
    pos = [ring.reshape(-1, 3)]
    u0, v0, u1, v1 = PATCH
    uu, vv = np.meshgrid(ang / (2 * np.pi), t)
    uv = [np.stack([u0 + (u1 - u0) * uu, v1 - (v1 - v0) * vv], -1).reshape(-1, 2)]
    tris = []
    r = np.arange(RINGS - 1)[:, None] * n
    s = np.arange(SEGMENTS)[None]
    a, b, c, d = r + s, r + s + 1, r + n + s, r + n + s + 1
    tris.append(np.stack([a, c, b], -1).reshape(-1, 3))
    tris.append(np.stack([b, c, d], -1).reshape(-1, 3))
    merge_from = [np.arange(RINGS) * n + SEGMENTS]
    merge_to = [np.arange(RINGS) * n]
    base = RINGS * n
    for k, flip in ((0, True), (RINGS - 1, False)):  # caps, lining colour
        cap = np.arange(SEGMENTS)
        pos.append(np.concatenate([ring[k, :SEGMENTS], centres[k][None]]))
        uv.append(np.tile(np.asarray(LINING_UV), (SEGMENTS + 1, 1)))
        centre = base + SEGMENTS
        ring_ids = base + cap
        nxt = base + (cap + 1) % SEGMENTS
        tri = np.stack([np.full(SEGMENTS, centre), nxt, ring_ids], -1)
        tris.append(tri[:, ::-1] if flip else tri)
        merge_from.append(ring_ids)
        merge_to.append(k * n + cap)
        base += SEGMENTS + 1
    pos = np.concatenate(pos).astype(np.float32)
    tris = np.concatenate(tris)
    if _signed_volume(pos, tris) < 0:
        tris = tris[:, ::-1]
    merges = np.concatenate(merge_from), np.concatenate(merge_to)
    return pos, tris, np.concatenate(uv).astype(np.float32), merges


def _signed_volume(p: np.ndarray, tris: np.ndarray) -> float:
    a, b, c = (p[tris[:, i]].astype(np.float64) for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def _merge_pairs(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge pairs (from, to) mapping every property vertex onto the first with the same key."""
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    to = first[inverse]
    dup = np.where(to != np.arange(len(keys)))[0]
    return dup, to[dup]


def is_closed(vertices: np.ndarray, faces: np.ndarray, weld: np.ndarray) -> bool:
    """Whether every edge of the welded mesh has exactly two faces, also after merging vertices
    by position as readers do (coincident vertices would pinch the surface there)."""
    import trimesh

    f = weld[faces]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
    _, counts = np.unique(e[:, 0] * (int(weld.max()) + 1) + e[:, 1], return_counts=True)
    return bool((counts == 2).all()) and trimesh.Trimesh(vertices, faces).is_watertight


def separate_coincident(vertices: np.ndarray, faces: np.ndarray, weld: np.ndarray) -> np.ndarray:
    """Move apart (by 10 µm, towards their one-ring centres) distinct welded vertices that lie
    within 0.1 µm of each other.  The union makes such pinches where the skirt cuts through
    places where the clothed body surface touches or crosses itself (crotch, gluteal cleft of
    some shapes); readers that merge vertices by position would fuse them into a non-manifold
    edge.  → vertices (a copy where changed)."""
    from scipy.spatial import cKDTree

    ids = np.unique(weld)
    pairs = cKDTree(vertices[ids]).query_pairs(1e-7, output_type="ndarray")
    if not len(pairs):
        return vertices
    vertices = vertices.copy()
    f = weld[faces]
    for w in np.unique(ids[pairs.max(1)]):
        ring = np.unique(f[(f == w).any(1)])
        step = vertices[ring[ring != w]].mean(0) - vertices[w]
        vertices[weld == w] += 1e-5 * step / max(np.linalg.norm(step), 1e-12)
    return vertices


def union_with_skirt(scan_v, scan_faces, scan_uvs, scan_to_body, skirt):
    """Boolean union (Manifold) of the UV-split clothed scan and the skirt.

    → vertices (N, 3), faces (F, 3), uvs (N, 2), welded vertex index (N,) (equal for the
    property vertices at one position), all float32 / int64."""
    import manifold3d

    body_merge = _merge_pairs(scan_to_body)
    parts = []
    for pos, tris, uvs, (mf, mt) in (
        (scan_v, scan_faces, scan_uvs, body_merge),
        skirt,
    ):
        props = np.ascontiguousarray(np.concatenate([pos, uvs], 1), np.float32)
        mesh = manifold3d.Mesh(
            vert_properties=props,
            tri_verts=np.ascontiguousarray(tris, np.uint32),
            merge_from_vert=np.ascontiguousarray(mf, np.uint32),
            merge_to_vert=np.ascontiguousarray(mt, np.uint32),
        )
        m = manifold3d.Manifold(mesh)
        if m.status() != manifold3d.Error.NoError:
            raise RuntimeError(f"skirt union: invalid input mesh ({m.status()})")
        parts.append(m)
    out = (parts[0] + parts[1]).to_mesh()
    props = np.asarray(out.vert_properties)
    faces = np.asarray(out.tri_verts).astype(np.int64)
    weld = np.arange(len(props))
    weld[np.asarray(out.merge_from_vert, np.int64)] = np.asarray(out.merge_to_vert, np.int64)
    return props[:, :3].copy(), faces, props[:, 3:5].copy(), weld


def paint_skirt(atlas: np.ndarray, seed: int) -> np.ndarray:
    """Paint the skirt patch (dark red with pleat lines and a hem band) and the cap lining
    into the free atlas strip v > 0.9 (in place; returns the atlas)."""
    size = atlas.shape[0]
    rng = np.random.default_rng(seed + 2)
    base = np.array([120, 22, 30], np.float32) * rng.uniform(0.85, 1.15)
    u0, v0, u1, v1 = PATCH
    rows = slice(0, int(np.floor(0.1 * size)))  # the texel rows that lie entirely in v > 0.9
    cols = slice(0, int(np.ceil(0.9 * size)))
    py, px = np.mgrid[rows, cols]
    u = ((px + 0.5) / size - u0) / (u1 - u0)
    t = np.clip((v1 - (1 - (py + 0.5) / size)) / (v1 - v0), 0, 1)  # 0 waist … 1 hem
    pleat = 0.8 + 0.2 * np.cos(np.pi * u * 24) ** 2  # 24 pleats around the skirt
    band = np.where(t > 0.92, 0.55, 1.0)  # a darker hem band
    atlas[rows, cols] = np.clip(base * (pleat * band)[..., None], 0, 255).astype(np.uint8)
    lu0, lv0, lu1, lv1 = LINING_BOX
    atlas[int((1 - lv1) * size) : int(np.ceil((1 - lv0) * size)),
          int(lu0 * size) : int(np.ceil(lu1 * size))] = (70, 15, 20)  # fmt: skip
    return atlas
