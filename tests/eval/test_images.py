"""Texture metrics: PSNR / SSIM over the union of silhouettes, on hand-computed images and on
real renders of a textured mesh against copies of it."""

import math

import numpy as np
import pytest
import trimesh

from xavatar.body.parts import PartLabel
from xavatar.data.xhumans import bake_vertex_colors
from xavatar.eval.images import (
    evaluation_cameras,
    frame_image_metrics,
    masked_psnr,
    masked_ssim,  # fmt: skip
    part_crop,
)


def test_masked_psnr_matches_hand_computed_values():
    a = np.zeros((8, 8, 3), np.uint8)
    b = a.copy()
    mask = np.zeros((8, 8), bool)
    mask[2:6, 2:6] = True
    b[mask] = 10  # every masked pixel off by 10 in every channel
    b[0, 0] = 255  # outside the mask: not counted
    assert masked_psnr(a, b, mask) == pytest.approx(20 * math.log10(255 / 10))
    b[2, 2] = 40  # one of 16 pixels off by 40: mse = (15·100 + 1600) / 16
    assert masked_psnr(a, b, mask) == pytest.approx(10 * math.log10(255**2 / (3100 / 16)))
    assert masked_psnr(a, a, mask) == math.inf
    assert math.isnan(masked_psnr(a, b, np.zeros_like(mask)))


def test_masked_ssim_is_one_for_equal_images_and_drops_with_noise():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, (32, 32, 3)).astype(np.uint8)
    mask = np.ones((32, 32), bool)
    assert masked_ssim(a, a, mask) == pytest.approx(1.0)
    noisy = np.clip(a + rng.normal(0, 40, a.shape), 0, 255).astype(np.uint8)
    assert masked_ssim(a, noisy, mask) < 0.9
    assert math.isnan(masked_ssim(a[:5, :5], a[:5, :5], mask[:5, :5]))  # under SSIM's window


@pytest.fixture(scope="module")
def striped_sphere():
    """A sphere textured with horizontal stripes through its UVs (v = height)."""
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.3)
    v = np.asarray(mesh.vertices)
    uvs = np.stack([np.arctan2(v[:, 0], v[:, 2]) / (2 * np.pi) + 0.5,
                    v[:, 1] / 0.6 + 0.5], -1).astype(np.float32)  # fmt: skip
    atlas = np.zeros((256, 256, 3), np.uint8)
    atlas[(np.arange(256) // 16) % 2 == 0] = (230, 40, 40)
    atlas[(np.arange(256) // 16) % 2 == 1] = (40, 200, 230)
    return mesh, uvs, atlas


def test_frame_metrics_rank_a_faithful_texture_above_a_blur_and_a_shift(striped_sphere):
    """The scan rendered from its atlas vs (a) the same surface with the atlas baked into
    vertex colours, (b) that surface in one average colour (the blur), (c) the faithful copy
    moved 5 cm (silhouette error): (a) scores high, (b) and (c) clearly lower; the face crop
    (every vertex labelled face) follows the same order and the hands are NaN."""
    mesh, uvs, atlas = striped_sphere
    colors = bake_vertex_colors(uvs, atlas)
    faithful = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colors, process=False)
    mean = np.broadcast_to(colors.mean(0).astype(np.uint8), colors.shape)
    blur = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=mean, process=False)
    moved = faithful.copy()
    moved.apply_translation([0.05, 0, 0])
    labels = np.full(len(mesh.vertices), int(PartLabel.FACE))
    reg = np.asarray(mesh.vertices)
    score = {name: frame_image_metrics(m, mesh, atlas, uvs, reg, labels, views=2, size=96)
             for name, m in [("faithful", faithful), ("blur", blur), ("moved", moved)]}  # fmt: skip
    assert score["faithful"]["all/psnr"] > 18, score["faithful"]
    assert score["faithful"]["all/ssim"] > 0.9
    for worse in ("blur", "moved"):
        assert score[worse]["all/psnr"] < score["faithful"]["all/psnr"] - 5, score[worse]
        assert score[worse]["all/ssim"] < score["faithful"]["all/ssim"] - 0.15
        assert score[worse]["face/psnr"] < score["faithful"]["face/psnr"]
    assert math.isnan(score["faithful"]["hands/psnr"])
    # the overlap PSNR measures texture alone: the blur loses on it, the moved copy much less
    assert score["blur"]["all/psnr_overlap"] < score["faithful"]["all/psnr_overlap"] - 5
    assert score["moved"]["all/psnr_overlap"] > score["moved"]["all/psnr"] + 3


def test_evaluation_cameras_frame_the_box_from_every_side():
    bounds = np.array([[-0.6, -0.9, -0.2], [0.6, 0.8, 0.4]])
    cams = evaluation_cameras(bounds, views=4, size=128)
    corners = np.array([[x, y, z] for x in bounds[:, 0] for y in bounds[:, 1]
                        for z in bounds[:, 2]])  # fmt: skip
    for cam in cams:
        uv, z = cam.project(corners)
        assert (z > 0).all() and (uv >= 0).all() and (uv <= 128).all()
        # the box fills a fair part of the view (not a speck in the middle)
        assert (uv.max(0) - uv.min(0)).max() > 0.6 * 128
    assert np.allclose(cams[0].center[[0, 1]], bounds.mean(0)[[0, 1]])  # front view on +z
    assert cams[0].center[2] > bounds[1, 2]
    assert part_crop(cams[0], corners[:1]) is None  # one point: under MIN_CROP
