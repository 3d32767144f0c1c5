"""Poisson reconstruction on a grid: splatting conserves mass, the indicator of oriented points
on known solids has its iso level where the surface is, and a solid seen in pieces closes."""

import numpy as np
import pytest
from skimage.measure import marching_cubes

from xavatar.ops.poisson import poisson_indicator, splat_trilinear


def _sphere(n, radius, centre, rng):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return centre + radius * d, d


def _at(chi, origin, cell, x):
    """χ at the grid node nearest x (3,)."""
    return chi[tuple(np.round((np.asarray(x) - origin) / cell).astype(int))]


def test_splat_keeps_the_total_and_the_centre_of_mass():
    rng = np.random.default_rng(0)
    points = rng.uniform(0.2, 0.8, (500, 3))
    values = rng.uniform(0.5, 2.0, (500, 1))
    grid = splat_trilinear(points, values, np.zeros(3), 0.1, (11, 11, 11))
    assert grid.shape == (11, 11, 11, 1)
    assert grid.sum() == pytest.approx(values.sum(), rel=1e-12)
    nodes = np.stack(np.meshgrid(*[0.1 * np.arange(11)] * 3, indexing="ij"), -1)
    centre = (nodes * grid).reshape(-1, 3).sum(0) / grid.sum()
    np.testing.assert_allclose(centre, (points * values).sum(0) / values.sum(), atol=1e-12)
    # a point whose node neighbourhood leaves the grid is dropped, not wrapped
    assert splat_trilinear(np.array([[1.05, 0.5, 0.5]]), np.ones((1, 1)), np.zeros(3), 0.1,
                           (11, 11, 11)).sum() == 0  # fmt: skip


@pytest.mark.parametrize("smoothing", [0.0, 1.0])
def test_the_iso_surface_of_a_sampled_sphere_is_the_sphere(smoothing):
    rng = np.random.default_rng(1)
    centre, radius, cell = np.array([0.03, -0.02, 0.01]), 0.3, 0.02
    points, normals = _sphere(40_000, radius, centre, rng)
    origin, shape = np.full(3, -0.6), (61, 61, 61)
    chi, iso = poisson_indicator(points, normals, origin, cell, shape, smoothing)
    verts, _, _, _ = marching_cubes(chi - iso, 0.0, spacing=(cell,) * 3)
    r = np.linalg.norm(verts + origin - centre, axis=1)
    assert abs(r.mean() - radius) < 0.25 * cell, r.mean()
    assert r.std() < 0.25 * cell, r.std()
    # inside is below the iso level, and the indicator is flat away from the surface
    def at(x):
        return _at(chi, origin, cell, x)

    assert at(centre) < iso < at(centre + [0.5, 0, 0])
    assert abs(at(centre) - at(centre + [0.15, 0, 0])) < 0.1 * abs(at(centre) - iso)


def test_a_solid_seen_in_pieces_with_uneven_sampling_still_closes():
    """Two half-spheres sampled by 'views' of different density — a thin front and a dense
    back, with a gap between them — bound one solid: the centre is inside, points beyond the
    gap outside."""
    rng = np.random.default_rng(2)
    points, normals = _sphere(60_000, 0.25, np.zeros(3), rng)
    front, back = points[:, 2] > 0.03, points[:, 2] < -0.03
    keep = (front & (rng.uniform(size=len(points)) < 0.2)) | back
    cell, origin, shape = 0.02, np.full(3, -0.5), (51, 51, 51)
    chi, iso = poisson_indicator(points[keep], normals[keep], origin, cell, shape, 1.0)
    def at(x):
        return _at(chi, origin, cell, x)

    assert at([0, 0, 0]) < iso and at([0.2, 0, 0]) < iso
    assert at([0.32, 0, 0]) > iso and at([0, 0, 0.35]) > iso and at([0, 0, -0.35]) > iso


def test_inward_normals_turn_the_far_field_inside():
    """What the depth prior's guard against wrong cameras reads: with inward normals the grid's
    border lies below the iso level."""
    rng = np.random.default_rng(3)
    points, normals = _sphere(20_000, 0.3, np.zeros(3), rng)
    origin, cell, shape = np.full(3, -0.5), 0.02, (51, 51, 51)
    for sign in (1.0, -1.0):
        chi, iso = poisson_indicator(points, sign * normals, origin, cell, shape)
        assert np.sign(np.median(chi[0] - iso)) == sign
