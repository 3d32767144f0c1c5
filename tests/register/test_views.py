"""The detector's views: smooth shading normals remove scanner noise but keep the shape, and
the shaded render uses them."""

import numpy as np
import trimesh

from xavatar.register.views import render_views, smooth_normals, view_cameras


def _noisy_sphere(noise_m: float, seed: int = 0):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    v = np.asarray(sphere.vertices, np.float64)
    rng = np.random.default_rng(seed)
    v = v + v / np.linalg.norm(v, axis=1, keepdims=True) * rng.normal(0, noise_m, (len(v), 1))
    return v, np.asarray(sphere.faces)


def _angle_deg(n, v):
    true = v / np.linalg.norm(v, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip((n * true).sum(1), -1, 1)))


def test_smooth_normals_remove_noise_and_keep_the_shape():
    v, f = _noisy_sphere(0.002)  # 2 mm radial noise at ~2 cm edges
    mesh = trimesh.Trimesh(v, f, process=False)
    smooth = smooth_normals(v, f)
    assert np.allclose(np.linalg.norm(smooth, axis=1), 1.0)
    # shading normal at each face centre: the face's own normal (flat shading) against the
    # interpolated smooth normals; the true normal there is radial
    centre = mesh.triangles_center
    interpolated = smooth[f].mean(1)
    interpolated /= np.linalg.norm(interpolated, axis=1, keepdims=True)
    flat_err = _angle_deg(np.asarray(mesh.face_normals), centre).mean()
    assert _angle_deg(interpolated, centre).mean() < 0.6 * flat_err
    clean_v, _ = _noisy_sphere(0.0)
    assert _angle_deg(smooth_normals(clean_v, f), clean_v).mean() < 1.0  # no bias on a clean mesh


def test_seam_duplicates_get_one_normal():
    v, f = _noisy_sphere(0.002)
    # split vertex 0 into a duplicate used by half of its faces (a UV seam)
    users = np.flatnonzero((f == 0).any(1))
    v2 = np.concatenate([v, v[:1]])
    f2 = f.copy()
    for i in users[: len(users) // 2]:
        f2[i][f2[i] == 0] = len(v)
    n = smooth_normals(v2, f2)
    assert np.allclose(n[0], n[-1], atol=1e-9)


def test_noisy_scan_renders_smoothly():
    v, f = _noisy_sphere(0.003)
    cam = view_cameras(v, count=1, image_height=200, image_width=200)[0]
    shaded = render_views(v, f, [cam])[0]
    flat = trimesh.Trimesh(v, f, process=False)
    from xavatar.render.raycast import render_mesh

    faceted = render_mesh(flat, cam, vertex_colors=np.full((len(v), 3), 200, np.uint8),
                          shading="lambert", background=(255, 255, 255))  # fmt: skip
    inside = shaded.mask & faceted.mask
    inside = inside[:, 1:] & inside[:, :-1]

    def jumps(render) -> float:  # pixel-to-pixel steps inside the silhouette
        return float(np.abs(np.diff(render.color[..., 0].astype(float), axis=1))[inside].mean())

    assert jumps(shaded) < 0.6 * jumps(faceted)  # speckle with face normals, smooth without
