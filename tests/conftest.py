"""Shared fixtures.  The Anny model is built once per test session (its ~50 s first build is
cached on disk by xavatar; `.ci/run` warms that cache before pytest starts)."""

import pytest
import torch

torch.set_num_threads(2)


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
