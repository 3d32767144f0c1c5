"""Mesh operations: winding numbers of self-intersecting meshes, and removing the surface that
lies inside another part of a mesh (the union a forward-skinned surface stands for)."""

import numpy as np
import pytest
import torch
import trimesh

from xavatar.model.meshing import (
    WindingNumber,
    embree_winding_numbers,
    extract_mesh,
    remove_interior,
    winding_numbers,
)
from xavatar.ops import embree

#: the two winding-number implementations: the numpy reference and the Embree ray caster
BACKENDS = {
    "grid": lambda v, f, p: WindingNumber(v, f)(p),
    "embree": embree_winding_numbers,
}
#: embreex is a dependency on x86_64 only (pyproject.toml)
needs_embree = pytest.mark.skipif(not embree.available(),
                                  reason="the Embree library of embreex does not load")  # fmt: skip
#: every backend, the Embree one skipped without embreex
BACKEND_PARAMS = [pytest.param(b, marks=needs_embree) if b == "embree" else b for b in BACKENDS]

CENTRE_B = np.array([0.12, 0.03, 0.01])


def _two_spheres():
    """Two overlapping closed spheres (r = 0.1 m) in one mesh, as a skinned surface whose two
    halves were moved onto each other."""
    a = trimesh.creation.icosphere(4, 0.1)
    b = a.copy()
    b.apply_translation(CENTRE_B)
    v = np.vstack([a.vertices, b.vertices])
    f = np.vstack([a.faces, b.faces + len(a.vertices)])
    return v, f


@pytest.mark.parametrize("backend", BACKEND_PARAMS)
def test_winding_numbers_count_overlapping_sheets(backend):
    v, f = _two_spheres()
    points = np.array([
        [0.0, 0.0, 0.0],  # inside a only
        CENTRE_B,  # inside b only
        0.5 * CENTRE_B,  # inside both
        [0.5, 0.0, 0.0],  # beside
        [0.0, 0.0, 0.3],  # above (the ray's direction)
        [0.0, 0.0, -0.3],  # below: the ray crosses both spheres, in and out
        [-3.0, -3.0, -3.0],  # outside the triangles' xy grid
    ])  # fmt: skip
    assert BACKENDS[backend](v, f, points).tolist() == [1, 1, 2, 0, 0, 0, 0]
    # a parity test calls the overlap outside: the case the winding number exists for
    parity = trimesh.Trimesh(v, f, process=False).ray.contains_points(points[:3])
    assert parity.tolist() == [True, True, False]


@pytest.mark.parametrize("backend", BACKEND_PARAMS)
def test_winding_numbers_match_the_analytic_inside_of_a_sphere(backend):
    sphere = trimesh.creation.icosphere(5, 0.3)
    sphere.apply_translation([0.05, 0.2, -0.1])
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.4, 0.4, (50_000, 3)) + [0.05, 0.2, -0.1]
    radius = np.linalg.norm(pts - [0.05, 0.2, -0.1], axis=1)
    clear = np.abs(radius - 0.3) > 0.002  # away from the faceted shell
    w = BACKENDS[backend](sphere.vertices, sphere.faces, pts)
    assert set(np.unique(w)) <= {0, 1}
    assert np.array_equal(w[clear] == 1, radius[clear] < 0.3)


@needs_embree
def test_winding_number_backends_agree_on_a_knot_of_sheets():
    """Five overlapping spheres of a coarse tessellation (winding numbers 0–5), queried at
    their own vertices pushed 1 mm out (what remove_interior asks) and at random points: the
    ray caster and the reference count the same crossings."""
    rng = np.random.default_rng(3)
    parts = [trimesh.creation.icosphere(3, r) for r in rng.uniform(0.05, 0.12, 5)]
    for m in parts:
        m.apply_translation(rng.uniform(-0.06, 0.06, 3))
    mesh = trimesh.util.concatenate(parts)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    probe = np.concatenate([v + 0.001 * np.asarray(mesh.vertex_normals),
                            rng.uniform(-0.2, 0.2, (20_000, 3))])  # fmt: skip
    reference = BACKENDS["grid"](v, f, probe)
    assert reference.max() >= 4  # the knot is several sheets deep
    assert np.array_equal(embree_winding_numbers(v, f, probe), reference)
    assert np.array_equal(winding_numbers(v, f, probe), reference)
    # along any ray the count is the same: random directions, and the probes' own normals
    # (what remove_interior casts), through a BVH that was built elsewhere and refitted here
    d = rng.normal(size=probe.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[: len(v)] = np.asarray(mesh.vertex_normals)
    from xavatar.ops.embree import TriangleBVH

    bvh = TriangleBVH(v + 0.3, f)
    bvh.update(v)
    along = embree_winding_numbers(v, f, probe, bvh=bvh, directions=d)
    assert np.array_equal(along, reference)


def test_remove_interior_keeps_the_union_surface():
    v, f = _two_spheres()
    kept_v, kept_f, index = remove_interior(v, f)
    assert np.array_equal(kept_v, v[index]) and kept_f.max() < len(kept_v)
    da = np.linalg.norm(kept_v, axis=1) - 0.1
    db = np.linalg.norm(kept_v - CENTRE_B, axis=1) - 0.1
    # kept vertices lie on the union's boundary: inside neither sphere (up to the one row of
    # faces that straddles the intersection curve, about one edge deep)
    outside_both = (da > -0.004) & (db > -0.004)
    assert outside_both.mean() > 0.99 and np.minimum(da, db).min() > -0.012
    # the union's exposed area is all there: samples of the true union boundary are near it
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    on_a, on_b = 0.1 * d, CENTRE_B + 0.1 * d
    union = np.concatenate([on_a[np.linalg.norm(on_a - CENTRE_B, axis=1) > 0.1],
                            on_b[np.linalg.norm(on_b, axis=1) > 0.1]])  # fmt: skip
    gap = trimesh.proximity.closest_point(trimesh.Trimesh(kept_v, kept_f), union)[1]
    assert np.percentile(gap, 99) < 0.006, np.percentile(gap, [50, 99])
    # about the overlap's share of the area went (two caps of height 0.1 - |c|/2)
    cap = 2 * np.pi * 0.1 * (0.1 - np.linalg.norm(CENTRE_B) / 2)
    removed = 1 - trimesh.Trimesh(kept_v, kept_f).area / trimesh.Trimesh(v, f).area
    assert abs(removed - cap / (4 * np.pi * 0.01)) < 0.03, removed


def test_remove_interior_leaves_a_simple_mesh_alone():
    box = trimesh.creation.box()
    v, f, index = remove_interior(np.asarray(box.vertices), np.asarray(box.faces))
    assert len(f) == len(box.faces) and np.array_equal(index, np.arange(len(box.vertices)))


def test_posed_mesh_drops_the_skinned_surface_inside_other_parts(anny_body):
    """Legs crossed: the naked-body avatar's skinned thighs run into each other.  The union
    (default) keeps no vertex deep inside the self-intersecting skinned mesh, the faces it
    drops are a small share, and ``interior="keep"`` is the skinned mesh itself."""
    import torch

    from xavatar.methods import get_method
    from xavatar.model.avatar import XAvatar
    from xavatar.model.extract import posed_mesh, vertex_normals
    from xavatar.train.init import template_weight_fn

    torch.manual_seed(0)
    avatar = XAvatar(get_method("xavatar").config("quick").model, anny_body).eval()
    avatar.deformer.skinning.fit_to(template_weight_fn(anny_body))  # the body's skinning
    p = anny_body.zero_params(1)
    names = [anny_body.bone_names[i] for i in anny_body.body_bones]  # body_pose's bones
    for side, angle in (("L", -0.5), ("R", 0.5)):  # thighs swung towards each other
        j = names.index(f"upperleg01.{side}")
        p.body_pose[0, 3 * j + 2] = angle
    with torch.no_grad():
        posed = anny_body(p)
        cond = anny_body.condition(p)
    args = (avatar, cond, posed.bone_transforms, 64, "fast")
    v_keep, f_keep, _ = posed_mesh(*args, interior="keep")
    v, f, colors = posed_mesh(*args)
    assert len(colors) == len(v) and 0 < len(f_keep) - len(f) < 0.2 * len(f_keep)
    # a vertex inside another part: 1 mm outside it the skinned mesh's winding number is ≥ 1
    def inside_others(vertices, faces):
        probe = vertices + 0.001 * vertex_normals(vertices, faces)
        return winding_numbers(v_keep, f_keep, probe) >= 1

    before, after = inside_others(v_keep, f_keep), inside_others(v, f)
    assert before.sum() > 100, before.sum()  # the crossing really made an overlap
    # left inside: only vertices of faces that straddle the intersection curve, each within
    # one edge of a vertex outside
    assert after.sum() < 0.5 * before.sum(), (after.sum(), before.sum())
    edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).max()
    from scipy.spatial import cKDTree

    gap = cKDTree(v[~after]).query(v[after])[0]
    assert gap.max() <= edge, (gap.max(), edge)


def _body_finger_ring(x: torch.Tensor) -> torch.Tensor:
    """Signed distance (m, inside-positive) of a sphere (r 0.3 m) with a finger (a capsule of
    r 1 cm) and a tilted ring (tube r 1.5 cm) around it: thin parts a coarse grid straddles."""
    body = 0.3 - x.norm(dim=-1)
    t = ((x[:, 0] - 0.28) / 0.17).clamp(0, 1)
    zero = torch.zeros_like(t)
    finger = 0.01 - (x - torch.stack([0.28 + 0.17 * t, zero, zero], -1)).norm(dim=-1)
    q = torch.stack([x[:, 0], 0.8 * x[:, 1] + 0.6 * x[:, 2], -0.6 * x[:, 1] + 0.8 * x[:, 2]], -1)
    ring = 0.015 - torch.stack([q[:, :2].norm(dim=-1) - 0.38, q[:, 2]], -1).norm(dim=-1)
    return torch.maximum(torch.maximum(body, finger), ring)


@pytest.mark.parametrize("scale", [30.0, 300.0, 3000.0])
def test_multiresolution_extraction_equals_the_dense_grid(scale):
    """Logits of a gentle, the prior's (300 / m) and a steep slope: the multi-resolution
    mesh is the one marching cubes gives on the fully evaluated grid, from a fraction of the
    evaluations."""

    def field(x):
        return scale * _body_finger_ring(x.double()).float()

    lo, hi = np.full(3, -0.5), np.full(3, 0.5)
    v_dense, f_dense, n_dense = extract_mesh(field, lo, hi, 128, band=float("inf"))
    v, f, n = extract_mesh(field, lo, hi, 128)
    assert len(f) == len(f_dense) and len(f) > 50_000
    assert np.abs(np.sort(v, 0) - np.sort(v_dense, 0)).max() < 1e-6
    assert n < 0.25 * n_dense, (n, n_dense)
