"""The body-SDF prior of the quick presets: its distance stays a bound on the true distance
outside the grids' box, so that the support limit holds at any distance from the body."""

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from xavatar.methods import get_method
from xavatar.model.avatar import XAvatar
from xavatar.model.prior import TRUNCATION


@pytest.fixture(scope="module")
def prior(anny_body):
    return XAvatar(get_method("xavatar").config("quick").model, anny_body).prior


def test_distance_outside_the_grid_box_bounds_the_true_distance(prior, anny_body):
    """Along rays leaving the body's box (behind the hips, beside a hand, above the head) the
    prior's distance is ≥ the true distance (up to the grid's error) and ≤ the true distance
    plus twice the gap to the box (triangle inequality: d(x) ≥ d(p) − |x − p| at the box point
    p), grows with the distance, and reads TRUNCATION far out.  A border-clamped lookup read
    the box margin's few centimetres everywhere out there."""
    cano = anny_body.canonical_vertices.detach().numpy()
    mesh = trimesh.Trimesh(cano, anny_body.faces.numpy(), process=False)
    tree = cKDTree(np.concatenate([mesh.sample(200_000, seed=0), cano]))
    lo, hi = prior.grids.box_min[0].numpy(), prior.grids.box_max[0].numpy()
    hips = cano[np.argmin(np.abs(cano[:, 1] - np.median(cano[:, 1])))]
    starts = [hips * [1, 1, 0] + [0, 0, cano[:, 2].min()],
              cano[cano[:, 0].argmax()], cano[cano[:, 1].argmax()]]  # fmt: skip
    dirs = [np.array([0, 0, -1.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])]
    for start, d in zip(starts, dirs, strict=True):
        t = np.linspace(0.0, 0.6, 61)[:, None]
        pts = (start + t * d).astype(np.float32)
        with torch.no_grad():
            got = prior.distance(torch.from_numpy(pts)).numpy()
        true = np.minimum(tree.query(pts)[0], TRUNCATION)
        gap = np.linalg.norm(pts - np.clip(pts, lo, hi), axis=-1)
        out = gap > 0
        assert out.sum() > 30  # most of each ray lies outside the box
        assert (got[out] >= true[out] - 0.004).all(), (got - true)[out].min()
        assert (got[out] <= true[out] + 2 * gap[out] + 0.004).all()
        assert (np.diff(got[out]) >= -1e-6).all()  # moving away never reads closer
        assert got[-1] == pytest.approx(TRUNCATION)
        assert got[out].max() > 0.2  # far beyond the margin (box pad 5 cm)


def test_distance_gradient_is_finite_inside_and_outside_the_box(prior):
    """The normals and the second-order training losses differentiate the prior: the gradient
    is finite everywhere (the box-gap root is taken of a clamped square) and, outside the box
    and below the truncation, has the unit-ish norm of a distance."""
    lo, hi = prior.grids.box_min[0], prior.grids.box_max[0]
    centre = (lo + hi) / 2
    inside = centre + torch.tensor([0.0, 0.0, 0.05])
    outside = torch.stack([lo[0] * 0 + centre[0], centre[1], lo[2] - 0.03])
    x = torch.stack([inside, outside]).requires_grad_(True)
    g = torch.autograd.grad(prior.distance(x).sum(), x)[0]
    assert torch.isfinite(g).all()
    assert 0.5 < g[1].norm() < 2.5, g[1]


def test_expression_prior_follows_the_body_models_expressions(anny_body):
    """With ``prior_expressions`` the prior's surface near the face moves with ψ: at the
    vertices of the star-pose body *with* an expression, the prior's distance is a fraction of
    the displacement the zero-expression prior reads there; without ψ (or outside the head
    box) nothing changes."""
    cfg = get_method("xavatar").config("quick").model
    cfg.prior_expressions = True
    prior = XAvatar(cfg, anny_body).prior
    names = anny_body.expression_labels
    psi = torch.zeros(1, anny_body.n_expression)
    psi[0, names.index("jawOpen")] = 1.0
    psi[0, names.index("mouthSmileLeft")] = 1.0
    basis = anny_body.expression_basis()
    moved = anny_body.canonical_vertices + (psi[0, :, None, None] * basis).sum(0)
    shift = (moved - anny_body.canonical_vertices).norm(dim=-1)
    sel = shift > 0.004  # vertices this expression moves by more than 4 mm
    assert sel.sum() > 50
    x = moved[sel][None]
    with torch.no_grad():
        plain = prior.distance(x).abs()
        follows = (prior.distance(x) - prior.expression_shift(x, psi)).abs()
        far = anny_body.canonical_vertices[anny_body.canonical_vertices[:, 1].argmin()][None, None]
        assert prior.expression_shift(far, psi).abs().max() == 0  # a foot: no shift
    # measured: medians 2.8 → 2.0 mm (first order: the lips' 5–14 mm motions are beyond it)
    assert plain.median() > 0.002, plain.median()
    assert follows.median() < 0.8 * plain.median(), (follows.median(), plain.median())
    # the avatar's score uses it (cond's expression part), and a zero ψ changes nothing
    out = torch.zeros(1, x.shape[1])
    zero = torch.zeros_like(psi)
    assert torch.equal(prior(out, x, zero), prior(out, x))
    assert (prior(out, x, psi) - prior(out, x)).abs().max() > 0.5  # logits per 300/m
    # without autograd only the head box's points are looked up: the same shifts as the
    # differentiable path, on a batch that mixes face points with a foot
    both = torch.cat([x, far], 1).expand(2, -1, -1)
    two = torch.cat([psi, 0.5 * psi])
    with torch.no_grad():
        fast = prior.expression_shift(both, two)
    exact = prior.expression_shift(both.clone().requires_grad_(True), two)
    assert torch.allclose(fast, exact.detach(), atol=1e-7) and fast[:, -1].abs().max() == 0


def test_displaced_prior_is_the_clothed_surface(prior, anny_body):
    """The ``displaced`` prior's zero level is the body moved by its per-vertex offsets (here
    2 cm along the normals, a uniform garment), where the body prior reads 2 cm outside; the
    same mesh overlapping itself still reads inside (winding number, not ray parity)."""
    from dataclasses import replace

    from xavatar.model.meshing import vertex_normals

    cano = anny_body.canonical_vertices.detach().numpy()
    normals = vertex_normals(cano, anny_body.faces.numpy())
    clothed = cano + 0.02 * normals
    cfg = replace(get_method("xavatar").config("quick").model, geometry_prior="displaced")
    displaced = XAvatar(cfg, anny_body, prior_vertices=clothed).prior
    rng = np.random.default_rng(0)
    pick = rng.choice(len(cano), 2000, replace=False)
    with torch.no_grad():
        on_clothes = displaced.distance(torch.from_numpy(clothed[pick]).float()).numpy()
        on_body = displaced.distance(torch.from_numpy(cano[pick]).float()).numpy()
        naked = prior.distance(torch.from_numpy(clothed[pick]).float()).numpy()
    # grid interpolation error: a few millimetres on the 2-3 cm body grid
    assert np.median(np.abs(on_clothes)) < 0.004, np.median(np.abs(on_clothes))
    assert np.median(on_body) < -0.008 and np.median(naked) > 0.012
    # without prior vertices (a checkpoint about to be loaded) it is the body prior
    plain = XAvatar(cfg, anny_body).prior
    for a, b in zip(plain.sdf, prior.sdf, strict=True):
        assert torch.equal(a, b)


def test_several_surfaces_combine_by_their_median_distance():
    """The ``scans`` prior's grids hold the per-voxel median of its surfaces' signed distances:
    of three concentric spheres (8, 12, 16 cm) the middle one, inside and outside, and one
    stray surface of three (a far blob) does not enter.  Distances beyond the exact band come
    from the sparse sample and stay within a few millimetres."""
    from xavatar.model.prior import BodySDFPrior

    spheres = [trimesh.creation.icosphere(4, r) for r in (0.08, 0.12, 0.16)]
    blob = trimesh.creation.icosphere(3, 0.03)
    blob.apply_translation([0.2, 0.0, 0.0])
    strays = [spheres[1], spheres[1], blob]
    box = [(torch.tensor([-0.3, -0.3, -0.3]), torch.tensor([0.3, 0.3, 0.3]), (40, 40, 40))]
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 3))
    x = x / np.linalg.norm(x, axis=1, keepdims=True) * rng.uniform(0.02, 0.28, (2000, 1))
    for surfaces in (spheres, strays):
        prior = BodySDFPrior(surfaces[0].vertices, surfaces[0].faces, box, samples=100_000,
                             surfaces=[(m.vertices, m.faces) for m in surfaces])  # fmt: skip
        with torch.no_grad():
            got = prior.distance(torch.from_numpy(x).float()).numpy()
        true = np.linalg.norm(x, axis=1) - 0.12
        # grid interpolation (1.5 cm voxels) + the sphere's facets + the sparse sample
        assert np.abs(got - true).max() < 0.008, np.abs(got - true).max()
        assert np.median(np.abs(got - true)) < 0.002
        assert ((got < 0) == (true < 0))[np.abs(true) > 0.01].all()


def test_part_gains_blend_across_the_part_border():
    """Two vertex clusters 10 cm apart, the first with gain 0.1: points at the first cluster
    read 0.1, at the second 1, and half way (equal distances) the mean, linear in between."""
    from xavatar.model.prior import part_gains

    verts = np.array([[0.0, 0, 0], [0.0, 0.01, 0], [0.1, 0, 0], [0.1, 0.01, 0]])
    gain = np.array([0.1, 0.1, 1.0, 1.0])
    x = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.05, 0, 0], [0.0525, 0, 0], [0.0475, 0, 0]])
    g = part_gains(verts, gain, x, blend=0.02)
    # at 0.0525: d_out − d_in = 0.0475 − 0.0525 = −0.005 → share 0.5 − 0.25 = 0.25
    expected = [0.1, 1.0, 0.55, 1 - 0.9 * 0.25, 1 - 0.9 * 0.75]
    assert np.allclose(g, expected, atol=1e-6), g


def test_residual_gain_scales_the_network_on_the_hands_only(anny_body):
    """``residual_scale_hands`` multiplies the residual logit at hand vertices (and only
    there: a foot keeps it whole); with it at 1 the prior is the plain residual sum."""
    from xavatar.body import PartLabel

    cfg = get_method("xavatar").config("quick").model
    cfg.residual_scale_hands = 1.0
    plain = XAvatar(cfg, anny_body).prior
    cfg.residual_scale_hands = 0.1
    gained = XAvatar(cfg, anny_body).prior
    v, lab = anny_body.canonical_vertices.detach(), anny_body.part_labels
    hand = v[lab == PartLabel.LEFT_HAND]
    rest = v[(lab != PartLabel.LEFT_HAND) & (lab != PartLabel.RIGHT_HAND)]
    # past the wrist blend and a voxel
    hand = hand[torch.cdist(hand, rest).min(1).values > 0.02][None]
    assert hand.shape[1] > 100
    foot = v[v[:, 1].argmin()][None, None]
    with torch.no_grad():
        for x, factor in ((hand, 0.1), (foot, 1.0)):
            one = torch.full(x.shape[:2], 2.0)
            base = plain(torch.zeros_like(one), x)
            assert torch.allclose(plain(one, x) - base, one)
            assert torch.allclose(gained(one, x) - base, factor * one, atol=1e-5)
    assert plain.gain is None and not any("gain" in k for k in gained.state_dict())
