"""The ``scans`` geometry prior's surfaces: train scans carried into the canonical pose along
their nearest posed registration vertices."""

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from xavatar.data.xhumans import Subject
from xavatar.train.displacements import canonical_scans


def test_a_minimal_subjects_scans_land_on_the_canonical_body(minimal_subject, anny_body):
    """A minimally clothed subject's scans are its posed body plus a few millimetres: carried
    into the canonical pose, every frame (each in another pose) lies on the star-pose body
    within those millimetres, limbs included — the wrong rotation of any one limb would put
    its points centimetres away."""
    subject = Subject.open(minimal_subject)
    surfaces = canonical_scans(subject, anny_body, frames=3)
    assert len(surfaces) == 3
    cano = anny_body.canonical_vertices.detach().numpy()
    body = trimesh.Trimesh(cano, anny_body.faces.numpy(), process=False)
    tree = cKDTree(np.concatenate([body.sample(200_000, seed=0), cano]))
    for vertices, faces in surfaces:
        assert faces.max() < len(vertices) and np.isfinite(vertices).all()
        d = tree.query(vertices)[0]
        assert np.median(d) < 0.004, np.median(d)
        assert np.quantile(d, 0.99) < 0.012, np.quantile(d, 0.99)
