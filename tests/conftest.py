"""Shared fixtures.  The Anny model is built once per test session (its ~50 s first build is
cached on disk by xavatar; `.ci/run` warms that cache before pytest starts)."""

import os

import pytest
import torch

# Under pytest-xdist every worker gets one thread: two workers × two OpenMP threads on two cores
# oversubscribe the CPU, and spinning OpenMP threads then slow the heavy tests many times over.
torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else 2)


@pytest.fixture(scope="session")
def anny_body():
    from xavatar.body import create_body_model

    return create_body_model("anny")


@pytest.fixture(scope="session")
def smplx_dir(tmp_path_factory):
    from xavatar.body.smplx_synthetic import write_synthetic_smplx

    directory = tmp_path_factory.mktemp("smplx_model")
    write_synthetic_smplx(directory)
    return directory


@pytest.fixture(scope="session")
def smplx_body(smplx_dir):
    from xavatar.body import create_body_model

    return create_body_model("smplx", smplx_dir)


def random_params(body, batch_size=3, scale=0.3, seed=0, expression=True):
    """Random poses on every joint group (body, fingers, jaw, eyes), expression and translation."""
    gen = torch.Generator().manual_seed(seed)
    p = body.zero_params(batch_size)
    for key in (
        "global_orient",
        "body_pose",
        "left_hand_pose",
        "right_hand_pose",
        "jaw_pose",
        "eye_pose",
        "transl",
    ):
        value = getattr(p, key)
        value.copy_(torch.randn(value.shape, generator=gen) * scale)
    if expression:
        if body.name == "anny":  # facial actions live in [0, 1]
            p.expression.copy_(torch.rand(p.expression.shape, generator=gen))
        else:
            p.expression.copy_(torch.randn(p.expression.shape, generator=gen))
    return p


@pytest.fixture(scope="session")
def tiny_subject(tmp_path_factory, anny_body):
    """A small clothed synthetic subject with RGB-D renders (2 train + 2 test takes)."""
    from xavatar.data.synth.config import SynthConfig
    from xavatar.data.synth.subject import synthesize_subject

    out = tmp_path_factory.mktemp("subject")
    cfg = SynthConfig(train_takes=2, test_takes=2, frames=4, test_frames=3, atlas_size=128,
                      rgbd=True, image_scale=0.4)  # fmt: skip
    synthesize_subject(out, cfg, force=True)
    return out


@pytest.fixture(scope="session")
def minimal_subject(tmp_path_factory, anny_body):
    from xavatar.data.synth.config import SynthConfig
    from xavatar.data.synth.subject import synthesize_subject

    out = tmp_path_factory.mktemp("minimal")
    cfg = SynthConfig(minimal=True, train_takes=1, test_takes=1, frames=3, test_frames=2,
                      atlas_size=64, seed=3)  # fmt: skip
    synthesize_subject(out, cfg, force=True)
    return out


#: Training sizes small enough for tests (dotted config fields of the neural methods).
SMALL = {"train.points_per_frame": 600, "train.normal_points": 40, "train.color_points": 100,
         "train.val_points": 1500, "train.log_every": 1, "train.rgb_start": 2,
         "train.val_every": 100}  # fmt: skip


def small_config(method: str = "xavatar", preset: str = "quick", **fields):
    """A neural method's preset at test sizes; ``fields`` override more (``train__steps=3``)."""
    from xavatar.methods import get_method, set_fields

    config = get_method(method).config(preset)
    set_fields(config, {**SMALL, **{k.replace("__", "."): v for k, v in fields.items()}})
    return config
