"""Part-aware point sampling: the official shares, the uniform share and box, labels."""

import numpy as np
import pytest

from xavatar.body import PartLabel
from xavatar.data.xhumans import Subject
from xavatar.train.data import PART_SHARES, _counts, frame_bbox, load_frames, sample_frame


def test_counts_follow_the_official_split_and_the_uniform_override():
    assert _counts(5700) == PART_SHARES
    c = _counts(1000, uniform_fraction=0.25)
    assert c["uniform"] == 250 and sum(c.values()) == pytest.approx(1000, abs=3)
    assert c["left_hand"] == c["right_hand"] and c["body"] == pytest.approx(2 * c["face"], abs=1)


def test_sampled_points_have_the_right_labels_and_box(tiny_subject, anny_body):
    from xavatar.data.subject_body import open_subject_body

    body = open_subject_body(Subject.open(tiny_subject), None, None)
    frame = load_frames(Subject.open(tiny_subject), "train", body)[0]
    rng = np.random.default_rng(0)
    pts, occ, labels, *_ = sample_frame(frame, 2000, 0.01, rng, True, 10, 10,
                                        uniform_fraction=0.5, uniform_pad=0.4)  # fmt: skip
    c = _counts(2000, 0.5)
    lo, hi = frame_bbox(frame, 0.4)
    uniform = pts[: c["uniform"]]
    assert (uniform >= lo).all() and (uniform <= hi).all()
    assert (uniform < frame_bbox(frame, 0.1)[0]).any()  # the wider box is really used
    assert (labels[: c["uniform"] + c["body"]] == PartLabel.BODY).all()
    hands = np.isin(labels, (PartLabel.LEFT_HAND, PartLabel.RIGHT_HAND))
    assert hands.sum() == c["left_hand"] + c["right_hand"]
    assert 0.05 < occ.mean() < 0.7  # near-surface samples are split inside / outside
