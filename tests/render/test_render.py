import numpy as np
import pytest
import trimesh

from xavatar.render import Camera, orbit_cameras, render_mesh
from xavatar.render.backproject import backproject
from xavatar.render.camera import look_at
from xavatar.render.raycast import sample_atlas


def _camera(eye=(0, 0, 3.0), target=(0, 0, 0), w=64, h=48, f=60.0):
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return Camera(k, look_at(np.array(eye, float), np.array(target, float)), w, h)


def test_look_at_is_opencv():
    cam = _camera()
    uv, z = cam.project(np.array([[0.0, 0, 0], [0.5, 0, 0], [0, 0.5, 0]]))
    assert uv[0] == pytest.approx([32, 24]) and z[0] == pytest.approx(3.0)
    assert uv[1, 0] > 32  # +X (subject's left) appears on the image right, seen from the front
    assert uv[2, 1] < 24  # +Y (up) appears toward the top (image y points down)
    assert cam.center == pytest.approx([0, 0, 3.0])


def test_sphere_depth_and_normals_are_exact():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    cam = _camera()
    r = render_mesh(sphere, cam)
    # the centre pixel sees the sphere's front pole at z = 3 - 0.5
    assert r.depth[24, 32] == pytest.approx(2.5, abs=2e-3)
    assert r.normal[24, 32] == pytest.approx([0, 0, 1], abs=0.06)  # a facet of the sphere
    # silhouette radius: f * 0.5 / sqrt(3² - 0.5²) ≈ 10.14 px → area π r²
    assert r.mask.sum() == pytest.approx(np.pi * (60 * 0.5 / np.sqrt(9 - 0.25)) ** 2, rel=0.05)
    assert (r.depth[~r.mask] == 0).all() and (r.color[~r.mask] == 0).all()


def test_vertex_colors_and_atlas_are_interpolated():
    box = trimesh.creation.box(extents=(1, 1, 1))
    colors = np.tile([10, 200, 30, 255], (len(box.vertices), 1)).astype(np.uint8)
    r = render_mesh(box, _camera(), vertex_colors=colors)
    assert (r.color[r.mask] == [10, 200, 30]).all()
    atlas = np.zeros((4, 4, 3), np.uint8)
    atlas[:2] = [255, 0, 0]  # top half of the image = v > 0.5
    uv = np.array([[0.5, 0.9], [0.5, 0.1]])
    assert sample_atlas(atlas, uv)[0] == pytest.approx([255, 0, 0])
    assert sample_atlas(atlas, uv)[1] == pytest.approx([0, 0, 0])


def test_backprojection_lies_on_surface_with_camera_facing_normals():
    torus = trimesh.creation.torus(0.5, 0.15, major_sections=96, minor_sections=48)
    k, ext = orbit_cameras(np.zeros(3), radius=3, height=1.0, count=8, width=160, height_px=120)
    for e in ext[:3]:
        cam = Camera(k, e, 160, 120)
        r = render_mesh(torus, cam)
        points, colors, normals = backproject(r.depth, cam, r.color)
        assert len(points) > 0.8 * r.mask.sum() * 0.7
        _, dist, tri = trimesh.proximity.closest_point(torus, points)
        assert np.percentile(dist, 95) < 2e-3
        to_cam = cam.center - points
        assert (np.einsum("ij,ij->i", normals, to_cam) > 0).all()
        assert np.median(np.abs(np.einsum("ij,ij->i", normals, torus.face_normals[tri]))) > 0.98


def test_orbit_matches_official_layout():
    k, ext = orbit_cameras(np.zeros(3))
    assert k[0, 0] == pytest.approx(600 / np.tan(np.radians(15)), rel=1e-6)  # ≈ 2239 px
    assert k[0, 2] == 400 and k[1, 2] == 600 and ext.shape == (100, 4, 4)
    centers = np.stack([Camera(k, e, 800, 1200).center for e in ext])
    assert np.linalg.norm(centers[:, [0, 2]], axis=1) == pytest.approx(np.full(100, 6.0))
