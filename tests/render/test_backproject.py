import numpy as np
import pytest
import trimesh

from xavatar.render import Camera, render_mesh
from xavatar.render.backproject import backproject, estimate_normals, free_space_points
from xavatar.render.camera import look_at

CENTER = np.array([0.2, 1.0, -0.3])
RADIUS = 0.3


def _sphere_view(eye):
    """A 0.3 m icosphere seen from ``eye`` (about 3 m away) by a 200 × 200 px camera."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    sphere.apply_translation(CENTER)
    k = np.array([[700.0, 0, 100], [0, 700.0, 100], [0, 0, 1]])
    cam = Camera(k, look_at(np.asarray(eye, float), CENTER), 200, 200)
    return render_mesh(sphere, cam), cam


@pytest.mark.parametrize("eye", [(0.2, 1.0, 2.7), (2.5, 2.0, 0.5)])
def test_normals_from_depth_match_the_analytic_sphere_normal(eye):
    r, cam = _sphere_view(eye)
    points, colors, normals = backproject(r.depth, cam, r.color)
    assert len(points) > 0.8 * r.mask.sum()  # only the silhouette rim is dropped
    offset = points - CENTER
    dist = np.linalg.norm(offset, axis=1)
    assert np.abs(dist - RADIUS).max() < 5e-4  # on the sphere (facets sag ≤ 0.05 mm)
    analytic = offset / dist[:, None]
    angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", normals, analytic), -1, 1)))
    p95 = np.percentile(angle, 95)
    print(f"normal error vs analytic: mean {angle.mean():.2f}°, p95 {p95:.2f}°")
    assert angle.mean() <= 5.0
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-6)
    assert (np.einsum("ij,ij->i", normals, cam.center - points) > 0).all()  # face the camera
    assert colors.shape == points.shape and colors.dtype == np.uint8


def test_normals_from_noisy_depth_stay_close():
    """With the 3 mm sensor noise of ``synth --depth-noise-mm 3`` (holes at grazing angles
    included) the neighbourhood fit still recovers the sphere's normals to a few degrees."""
    from xavatar.data.synth.subject import depth_sensor_noise

    r, cam = _sphere_view((0.2, 1.0, 2.7))
    rng = np.random.default_rng(0)
    z_ref = np.linalg.norm(cam.center - CENTER)
    depth = depth_sensor_noise(r.depth, r.normal, cam.pixel_rays()[1], z_ref, 3.0, rng)
    points, _, normals = backproject(depth, cam)
    analytic = (points - CENTER) / np.linalg.norm(points - CENTER, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", normals, analytic), -1, 1)))
    print(f"normal error with 3 mm noise: mean {angle.mean():.2f}°")
    assert angle.mean() <= 6.0


def test_estimate_normals_fits_planes_and_faces_the_viewpoint():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.5, 0.5, (3000, 2))
    plane = np.c_[xy, 0.2 * xy[:, 0] + 0.1 * xy[:, 1]]  # z = 0.2 x + 0.1 y
    want = np.array([-0.2, -0.1, 1.0]) / np.linalg.norm([-0.2, -0.1, 1.0])
    up = estimate_normals(plane, np.array([0, 0, 5.0]))
    assert np.abs(up - want).max() < 1e-9
    down = estimate_normals(plane, np.array([0, 0, -5.0]))
    assert np.abs(down + want).max() < 1e-9
    # a point with no neighbour within the radius: the direction toward the viewpoint
    lonely = estimate_normals(np.vstack([plane, [[3.0, 0, 0]]]), np.array([3.0, 4, 0]))
    assert lonely[-1] == pytest.approx([0, 1, 0])
    assert estimate_normals(np.zeros((0, 3)), np.zeros(3)).shape == (0, 3)


def test_free_space_points_are_outside_the_observed_surface():
    """Free-space carving samples: every point lies outside the sphere (in front of what the
    camera saw, or on background rays beside it), at least the front margin off its surface,
    and both kinds are drawn."""
    r, cam = _sphere_view((0.2, 1.0, 2.7))
    rng = np.random.default_rng(0)
    free = free_space_points(r.depth, cam, 2000, rng)
    assert free.shape == (2000, 3)
    dist = np.linalg.norm(free - CENTER, axis=1) - RADIUS
    assert dist.min() > 0.005, dist.min()  # ≥ 2 cm along the ray: ≥ ~0.5 cm from the sphere
    uv, z = cam.project(free)
    px = np.clip(uv.astype(int), 0, 199)
    on_sphere = r.mask[px[:, 1], px[:, 0]]
    assert 800 <= on_sphere.sum() <= 1200  # half in front of the surface, half beside it
    assert (z[on_sphere] < r.depth[px[on_sphere, 1], px[on_sphere, 0]] - 0.019).all()
    assert len(free_space_points(np.zeros((10, 10)), cam, 100, rng)) == 0
