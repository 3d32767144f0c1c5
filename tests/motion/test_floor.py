"""Imported bodies stand on the floor as their source does: AMASS SMPL-X / SMPL-H npz onto Anny
without the SMPL-X files (a template skeleton for the source), and a BVH of a skeleton with
other proportions."""

import numpy as np
import pytest
import torch

from tests.motion.helpers import walk
from xavatar.motion.bvh import read_bvh
from xavatar.motion.export import write_body_bvh, write_body_npz
from xavatar.motion.importer import motion_params


def _soles(body, params) -> torch.Tensor:
    """(T, 2) height of the lowest skin point of each foot (vertices skinned mostly to the
    ankle bone or below it), from the backend's own mesh."""
    from xavatar.motion.skeletons import TARGET_BONES

    with torch.no_grad():
        v = body(params).vertices
    owner = body.skinning_weights.argmax(1)
    out = []
    for side in ("left", "right"):
        ankle = (
            side + "_ankle" if body.name == "smplx" else TARGET_BONES["anny"][f"{side}_ankle"][0]
        )
        below = {body.bone_names.index(ankle)}
        for j, p in enumerate(body.parents):  # parents come first
            if p in below:
                below.add(j)
        mine = torch.isin(owner, torch.tensor(sorted(below)))
        out.append(v[:, mine, 1].min(1).values)
    return torch.stack(out, 1)


def _walk_on_the_floor(body, frames):
    """A walk whose lowest sole touches the floor (Y = 0) in every frame."""
    params = walk(body, frames)
    params.transl[:, 1] -= _soles(body, params).min(1).values
    return params


@pytest.mark.parametrize("layout", ["smplx", "smplh"])
def test_amass_onto_anny_without_smplx_files_stands_on_the_floor(
    smplx_body, anny_body, tmp_path, layout
):
    # the source: the tests' synthetic SMPL-X (legs 2 % longer than the importer's template,
    # straight where the template's slant, a short tube foot), AMASS keys, Z up
    params = _walk_on_the_floor(smplx_body, 60)
    src = _soles(smplx_body, params).min(1).values
    path = tmp_path / "walk.npz"
    write_body_npz(path, smplx_body, params, 30.0)
    if layout == "smplh":  # 156 columns: body and hands, no jaw and eyes
        with np.load(path) as f:
            poses = f["poses"]
            np.savez(path, poses=np.concatenate([poses[:, :66], poses[:, 75:]], 1),
                     trans=f["trans"], mocap_framerate=30.0)  # fmt: skip
    got, report = motion_params(path, anny_body, 30.0)
    assert report["source"].startswith(f"AMASS {'SMPL-X' if layout == 'smplx' else 'SMPL-H'}")
    err = (_soles(anny_body, got).min(1).values - src).abs() * 100  # cm
    # measured: max 1.93 cm (sinking), mean 0.70 cm; without the floor step (shift −3.1 cm) the
    # body floated: max 3.61 cm, mean 2.80 cm
    assert float(err.max()) < 2.0 and float(err.mean()) < 1.0, (float(err.max()), float(err.mean()))
    assert report["floor"]["shift_m"] < -0.02


def test_bvh_of_another_skeleton_keeps_the_feet_at_their_heights(smplx_body, anny_body, tmp_path):
    # the synthetic SMPL-X's skeleton (other proportions than Anny's) as a BVH in centimetres
    params = _walk_on_the_floor(smplx_body, 45)
    write_body_bvh(tmp_path / "walk.bvh", smplx_body, params, 30.0)
    got, report = motion_params(tmp_path / "walk.bvh", anny_body, 30.0)
    assert report["family"] == "smplx" and "floor" not in report  # its own skeleton: exact
    src = report["source_positions"]  # (T, J, 3) scaled to Anny's legs
    names = read_bvh(tmp_path / "walk.bvh").names
    with torch.no_grad():
        joints = anny_body(got).joints
    worst = 0.0
    pairs = (("left_ankle", "foot.L"), ("right_ankle", "foot.R"), ("left_foot", "toe3-1.L"),
             ("right_foot", "toe3-1.R"))  # fmt: skip
    for smplx_joint, anny_bone in pairs:
        height = joints[:, anny_body.bone_names.index(anny_bone), 1]
        worst = max(worst, float((height - src[:, names.index(smplx_joint), 1]).abs().max()))
    assert worst < 0.02, worst  # measured: ankles ≤ 1.6 mm, toes ≤ 4.9 mm
