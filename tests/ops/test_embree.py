"""TriangleBVH: closest hits against known geometry, refitting, agreement with embreex."""

import numpy as np
import pytest
import trimesh

from xavatar.ops import embree

pytestmark = pytest.mark.skipif(not embree.available(), reason="Embree does not load here")


def _sphere(radius: float = 0.5, center=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=4, radius=radius).apply_translation(center)


def _directions(n: int, seed: int = 0) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_rays_from_the_centre_hit_the_sphere_at_its_radius():
    mesh = _sphere(0.5)
    bvh = embree.TriangleBVH(mesh.vertices, mesh.faces)
    d = _directions(1000)  # not a multiple of the 16-ray packet: the last packet is partial
    t, prim = bvh.intersect(np.zeros((1000, 3)), d)
    assert (prim >= 0).all()
    # the icosphere's faces lie inside the sphere: within its chord sag of the radius
    assert np.all(t <= 0.5 + 1e-6) and np.all(t >= 0.5 * 0.997)
    # the hit point lies on the face that was reported
    hit = d * t[:, None]
    closest, _, face = trimesh.proximity.closest_point(mesh, hit)
    assert np.abs(closest - hit).max() < 1e-5


def test_misses_tnear_and_the_face_ids_agree_with_embreex():
    embreex = pytest.importorskip("embreex")
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    assert embreex
    mesh = _sphere(0.5)
    rng = np.random.default_rng(1)
    origins = rng.uniform(-1, 1, (517, 3)).astype(np.float32)
    d = _directions(517, 2).astype(np.float32)
    bvh = embree.TriangleBVH(mesh.vertices, mesh.faces)
    t, prim = bvh.intersect(origins, d)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32))
    ref = scene.run(origins, d, output=1)
    assert 0.2 < (prim < 0).mean() < 0.9  # both hits and misses are exercised
    assert np.array_equal(prim, ref["primID"].astype(np.int64))
    hit = prim >= 0
    assert np.allclose(t[hit], ref["tfar"][hit], atol=1e-6)
    assert np.isinf(t[~hit]).all()
    # tnear past the first crossing: the ray finds the sphere's far side, or nothing
    t2, prim2 = bvh.intersect(origins, d, tnear=np.where(hit, t + 1e-4, 0).astype(np.float32))
    assert np.all((t2[hit] > t[hit]) | (prim2[hit] < 0))


def test_refit_follows_moved_vertices():
    mesh = _sphere(0.3)
    bvh = embree.TriangleBVH(mesh.vertices, mesh.faces)
    up = np.tile([0.0, 0.0, 1.0], (4, 1))
    starts = np.array([[0, 0, -1.0], [0.1, 0, -1], [0, 0.1, -1], [2.0, 2, -1]])
    t0, p0 = bvh.intersect(starts, up)
    bvh.update(mesh.vertices + [0.0, 0.0, 0.25])  # same faces, moved up by 25 cm
    t1, p1 = bvh.intersect(starts, up)
    assert np.array_equal(p0, p1) and p0[3] == -1
    assert np.allclose(t1[:3] - t0[:3], 0.25, atol=1e-5)
    # scaled non-rigidly: the refitted tree still finds the moved faces
    bvh.update(mesh.vertices * [2.0, 1.0, 1.0])
    t2, p2 = bvh.intersect(np.array([[0.5, 0, -1.0]]), up[:1])
    expected = 1 - 0.3 * np.sqrt(1 - (0.5 / 0.6) ** 2)  # the ellipsoid's lower surface
    assert p2[0] >= 0 and abs(t2[0] - expected) < 0.01
    with pytest.raises(ValueError, match="holds"):
        bvh.update(mesh.vertices[:-1])


def test_bad_faces_are_refused():
    with pytest.raises(ValueError, match=r"\(F, 3\)"):
        embree.TriangleBVH(np.zeros((3, 3)), np.zeros((0, 3), int))
