"""Poisson surface reconstruction on a regular grid (Kazhdan, Bolitho & Hoppe 2006, the
original unscreened form): oriented points → an indicator function whose level set at the
points' mean value is a closed surface.

The points' normals, splatted trilinearly onto the grid and smoothed by a Gaussian, are the
indicator's gradient field V; the indicator χ solves the Poisson equation ∇²χ = ∇·V, here
with a fast Fourier transform on the grid (periodic: leave a margin around the points).  No
octree and no screening: the grids this serves are ~10⁶ cells (a body at 1 cm), which an FFT
solves in about a second.  Unlike a signed distance from the nearest points' normals (Hoppe
1992), the solution is global, so a surface seen in pieces by different views — the back of
a skirt between the legs — still closes into one interior.
"""

import numpy as np


def _on_grid(g: np.ndarray, shape: tuple) -> np.ndarray:
    """(N,) bool: grid coordinates g (N, 3) whose 2×2×2 node neighbourhood is on the grid."""
    base = np.floor(g)
    return np.all((base >= 0) & (base < np.asarray(shape) - 1), axis=1)


def splat_trilinear(
    points: np.ndarray, values: np.ndarray, origin: np.ndarray, cell: float, shape: tuple
) -> np.ndarray:
    """Scatter ``values`` (N, C) at ``points`` (N, 3) onto the nodes of a grid (node (i, j, k)
    at origin + cell·(i, j, k)) with trilinear weights → (*shape, C).  Points whose 2×2×2 node
    neighbourhood leaves the grid are dropped."""
    g = (np.asarray(points, np.float64) - origin) / cell
    inside = _on_grid(g, shape)
    base = np.floor(g[inside]).astype(np.int64)
    frac = g[inside] - base
    values = np.asarray(values, np.float64)[inside]
    size = int(np.prod(shape))
    out = np.zeros((values.shape[1], size))
    for corner in np.ndindex(2, 2, 2):
        weight = np.prod(np.where(corner, frac, 1.0 - frac), axis=1)
        flat = np.ravel_multi_index((base + corner).T, shape)
        for c in range(values.shape[1]):
            out[c] += np.bincount(flat, weight * values[:, c], minlength=size)
    return np.moveaxis(out.reshape((values.shape[1], *shape)), 0, -1)


def poisson_indicator(
    points: np.ndarray,
    normals: np.ndarray,
    origin: np.ndarray,
    cell: float,
    shape: tuple,
    smoothing: float = 1.0,
) -> tuple[np.ndarray, float]:
    """The indicator χ (*shape) of the solid that oriented ``points`` (N, 3) with outward unit
    ``normals`` (N, 3) bound, on the grid of :func:`splat_trilinear`, and its iso level (the
    mean of χ at the points on the grid; points off it are left out of both).  χ rises
    outward: χ < iso is inside.  ``smoothing`` is the Gaussian's σ in cells (the filter
    Kazhdan et al. splat with)."""
    from scipy.ndimage import gaussian_filter, map_coordinates

    field = splat_trilinear(points, normals, origin, cell, shape)
    if smoothing > 0:
        field = np.stack([gaussian_filter(field[..., c], smoothing) for c in range(3)], -1)
    divergence = sum(np.gradient(field[..., c], axis=c) for c in range(3))
    # the 7-point Laplacian's symbol on the periodic grid: Σ_c 2 cos(ω_c) − 2
    freqs = np.meshgrid(*[np.fft.fftfreq(n) * 2 * np.pi for n in shape], indexing="ij", sparse=True)
    symbol = sum(2 * np.cos(w) - 2 for w in freqs)
    symbol[(0,) * len(shape)] = 1.0  # the mean of χ is free: set to 0 below
    spectrum = np.fft.rfftn(divergence)
    spectrum /= symbol[..., : spectrum.shape[-1]]  # cos is even: rfft's half = fft's first half
    spectrum[(0,) * len(shape)] = 0.0
    chi = np.fft.irfftn(spectrum, s=shape)
    # the iso level over the points that were splatted (map_coordinates reads 0 off the grid)
    g = (np.asarray(points, np.float64) - origin) / cell
    at_points = map_coordinates(chi, g[_on_grid(g, shape)].T, order=1)
    return chi, float(at_points.mean())
