"""The fast poser against the backends' own forward pass (the reference)."""

import torch

from tests.conftest import random_params
from xavatar.body.pose import params_from_rotations
from xavatar.fitting.poser import Poser


def _max_error(poser, body, params):
    with torch.no_grad():
        ref = body(params)
        v, j = poser(poser.rotations_of(params), params.transl, params.expression)
    return (v - ref.vertices).norm(dim=-1).max().item(), (j - ref.joints).norm(dim=-1).max().item()


def test_anny_poser_matches_the_backend(anny_body):
    params = random_params(anny_body, batch_size=2, scale=0.3)
    params.expression.mul_(0.5)
    dense = Poser(anny_body, top_k=0)
    v_err, j_err = _max_error(dense, anny_body, params)
    assert v_err < 2e-5 and j_err < 2e-5  # exact: Anny has no pose correctives
    v_err, _ = _max_error(Poser(anny_body, top_k=8), anny_body, params)
    assert v_err < 1e-3  # the top-8 bones carry all but a sliver of every vertex's weight


def test_smplx_poser_leaves_out_only_pose_correctives(smplx_body):
    params = random_params(smplx_body, batch_size=2, scale=0.2)
    # the rest skeleton (flat hands: zero hand pose is SMPL-X's curled hand mean) + expression
    no_pose = params_from_rotations(
        smplx_body,
        torch.zeros(1, smplx_body.num_bones, 3),
        torch.tensor([[0.1, -0.2, 0.3]]),
        params.expression[:1],
    )
    poser = Poser(smplx_body, top_k=0)
    v_err, j_err = _max_error(poser, smplx_body, no_pose)
    assert v_err < 1e-5 and j_err < 1e-5  # rest pose + expression + translation: exact
    v_err, j_err = _max_error(poser, smplx_body, params)
    assert j_err < 1e-5  # joints never see correctives
    assert 0 < v_err < 0.05  # vertices differ by the pose blend shapes only


def test_shape_basis_is_exact_for_smplx_and_close_for_anny(smplx_body, anny_body):
    for body, step, offset, tol in ((smplx_body, 1.0, 0.5, 1e-4), (anny_body, 0.05, 0.05, 2e-3)):
        poser = Poser(body, shape_step=step, top_k=0)
        delta = torch.full((body.n_shape,), offset)
        params = params_from_rotations(body, torch.zeros(1, body.num_bones, 3), torch.zeros(1, 3))
        params.shape = body.subject_shape + delta
        with torch.no_grad():
            ref = body(params)
            v, _ = poser(poser.rotations_of(params), params.transl, None, delta)
        assert (v - ref.vertices).norm(dim=-1).max() < tol, body.name


def test_poser_gradients_match_finite_differences(anny_body):
    poser = Poser(anny_body, top_k=8).double()
    params = random_params(anny_body, batch_size=1, scale=0.2).to(dtype=torch.float64)
    rot = poser.rotations_of(params).detach().requires_grad_(True)
    pick = torch.arange(0, poser.num_vertices, 997)
    v, _ = poser(rot, params.transl.double(), params.expression.double(), vertices=pick)
    v.sum().backward()
    j, eps = anny_body.bone_names.index("lowerarm01.L"), 1e-6
    for axis in range(3):
        plus, minus = rot.detach().clone(), rot.detach().clone()
        plus[0, j, axis] += eps
        minus[0, j, axis] -= eps
        tr, ex = params.transl.double(), params.expression.double()
        fd = (poser(plus, tr, ex, vertices=pick)[0].sum()
              - poser(minus, tr, ex, vertices=pick)[0].sum()) / (2 * eps)  # fmt: skip
        assert abs(fd.item() - rot.grad[0, j, axis].item()) < 1e-5 * max(1.0, abs(fd.item()))


def test_poser_without_expressions_is_the_backend_at_zero_expression(anny_body):
    params = random_params(anny_body, batch_size=2, scale=0.3, expression=False)
    poser = Poser(anny_body, expressions=False)
    assert poser.expression_basis.shape[0] == 0
    v_err, j_err = _max_error(poser, anny_body, params)
    assert v_err < 1e-3 and j_err < 2e-5
    back = poser.params_of(poser.rotations_of(params), params.transl, torch.zeros(2, 0))
    assert back.expression.shape == params.expression.shape and not back.expression.any()
