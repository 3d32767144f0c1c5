"""A fast differentiable poser for a body of fixed shape: rest skeleton + linear expression
basis + sparse linear blend skinning.

The backends recompute their whole rest model (shape and expression blend shapes, the skeleton)
on every call; a fit that moves only the pose and the expression does not need that.  The poser
evaluates the backend once at build time and then poses with forward kinematics and LBS:

    v_rest(ψ) = v_0 + Σ_k ψ_k E_k,  r(ψ) = r_0 + Σ_k ψ_k F_k     (V, 3) and (J, 3) rest joints
    G_j = G_parent(j) · R_j,  p_j = p_parent + G_parent (r_j − r_parent),  p_root = r_root + t
    v = Σ_j w_vj (G_j (v_rest − r_j) + p_j)

with R_j the *absolute* local rotations of :mod:`xavatar.body.pose`.  This is exact for Anny
(linear facial actions, no pose correctives) and leaves out SMPL-X's pose correctives (a few
millimetres at bent elbows and knees); the full ``body.forward`` is the reference
(``tests/fitting/test_poser.py`` measures both).
"""

import torch
from torch import Tensor, nn

from xavatar.body.base import BodyModel, BodyParams
from xavatar.body.lbs import axis_angle_to_matrix
from xavatar.body.pose import body_rotations, forward_kinematics, params_from_rotations


class Poser(nn.Module):
    """Pose ``body`` (with ``shape``, default the model's subject shape) fast.

    Args:
        body: the body model.
        shape: (n_shape,) or None.
        top_k: bones kept per vertex (weights renormalised); 0 keeps all.
        shape_step: with a value, also build a linear shape basis around ``shape`` by finite
            differences of that size (SMPL-X is linear in β: 1.0 is exact; Anny's phenotype is
            smooth: 0.05), so that :meth:`forward` can take a shape offset.
        expressions: build the expression basis (one backend call per 16 expressions, most of
            the build time); without it ``n_expr = 0`` and an expression given to
            :meth:`forward` is ignored (a fit of the pose only).
    """

    def __init__(
        self,
        body: BodyModel,
        shape: Tensor | None = None,
        top_k: int = 8,
        shape_step: float | None = None,
        expressions: bool = True,
    ) -> None:
        super().__init__()
        self.body_name = body.name
        self.parents = list(body.parents)
        j, e = body.num_bones, (body.n_expression if expressions else 0)
        dtype = body.skinning_weights.dtype
        with torch.no_grad():
            zero = params_from_rotations(body, torch.zeros(1, j, 3, dtype=dtype),
                                         torch.zeros(1, 3, dtype=dtype))  # fmt: skip
            if shape is not None:
                zero.shape = shape.reshape(1, -1).to(dtype)
            out = body(zero, validate=False)
            rest_vertices, rest_joints = out.vertices[0], out.joints[0]
            basis = torch.zeros(e, *rest_vertices.shape, dtype=dtype)
            joint_basis = torch.zeros(e, *rest_joints.shape, dtype=dtype)
            for start in range(0, e, 16):  # unit expressions, a few per backend call
                stop = min(start + 16, e)
                m = stop - start
                batch = params_from_rotations(body, torch.zeros(m, j, 3, dtype=dtype),
                                              torch.zeros(m, 3, dtype=dtype))  # fmt: skip
                batch.expression = torch.eye(e, dtype=dtype)[start:stop]
                if shape is not None:
                    batch.shape = zero.shape.expand(stop - start, -1)
                moved = body(batch, validate=False)
                basis[start:stop] = moved.vertices - rest_vertices
                joint_basis[start:stop] = moved.joints - rest_joints
            if shape_step is not None:
                center = (body.subject_shape if shape is None else shape).reshape(1, -1).to(dtype)
                n = center.shape[1]
                batch = params_from_rotations(body, torch.zeros(n, j, 3, dtype=dtype),
                                              torch.zeros(n, 3, dtype=dtype))  # fmt: skip
                batch.shape = center + shape_step * torch.eye(n, dtype=dtype)
                if body.name == "anny":  # phenotype lives in [0, 1]: step inwards at the edges
                    batch.shape = torch.where(batch.shape > 1, center - shape_step, batch.shape)
                step = (batch.shape - center).sum(1).view(n, 1, 1)
                moved = body(batch, validate=False)
                self.register_buffer("shape_basis", (moved.vertices - rest_vertices) / step)
                self.register_buffer("shape_joint_basis", (moved.joints - rest_joints) / step)
                self.register_buffer("shape_center", center[0].clone())
        weights = body.skinning_weights
        if 0 < top_k < j:
            value, index = weights.topk(top_k, dim=1)
        else:
            value, index = weights, torch.arange(j).expand(weights.shape[0], -1)
        self.register_buffer("rest_vertices", rest_vertices.clone())
        self.register_buffer("rest_joints", rest_joints.clone())
        self.register_buffer("expression_basis", basis)
        self.register_buffer("expression_joint_basis", joint_basis)
        # dense (V, J) with the top-k kept: blending the bones' affine maps is then one
        # matrix product, forward and backward (3× faster per fit step than gathering k
        # transforms per vertex, whose backward is a scatter-add)
        dense = torch.zeros_like(weights).scatter_(1, index, value / value.sum(1, keepdim=True))
        self.register_buffer("blend_weights", dense)
        self._body = [body]  # not a submodule: the poser is light and never moves the body

    @property
    def num_vertices(self) -> int:
        return self.rest_vertices.shape[0]

    def rotations_of(self, params: BodyParams) -> Tensor:
        """(B, J, 3) absolute axis-angle rotations of ``params``."""
        return body_rotations(self._body[0], params)

    def params_of(self, rotations: Tensor, transl: Tensor, expression: Tensor) -> BodyParams:
        """The BodyParams of absolute rotations (B, J, 3), translation (B, 3), expression
        (B, n_expr; zero expression when n_expr = 0)."""
        if expression is not None and not expression.shape[-1]:
            expression = None
        return params_from_rotations(self._body[0], rotations, transl, expression)

    def forward(
        self,
        rotations: Tensor,
        transl: Tensor,
        expression: Tensor | None = None,
        shape_offset: Tensor | None = None,
        vertices: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """rotations (B, J, 3) absolute axis-angle, transl (B, 3), expression (B, n_expr),
        shape_offset (n_shape,) from the build shape (needs ``shape_step``), vertices (N,)
        indices to pose only those (default all)
        → posed vertices (B, V|N, 3), joints (B, J, 3)."""
        b = rotations.shape[0]
        sel = slice(None) if vertices is None else vertices
        rest = self.rest_vertices[sel].expand(b, -1, -1)
        joints = self.rest_joints.expand(b, -1, -1)
        if shape_offset is not None:
            rest = rest + torch.einsum("s,svc->vc", shape_offset, self.shape_basis[:, sel])
            joints = joints + torch.einsum("s,sjc->jc", shape_offset, self.shape_joint_basis)
        if expression is not None and len(self.expression_basis):  # face bones move (~1 mm)
            rest = rest + torch.einsum("be,evc->bvc", expression, self.expression_basis[:, sel])
            joints = joints + torch.einsum("be,ejc->bjc", expression, self.expression_joint_basis)
        glob, pos = forward_kinematics(
            axis_angle_to_matrix(rotations), joints, self.parents, joints[:, 0] + transl
        )
        # per vertex Σ_k w_k (G_k (v − r_k) + p_k) = (Σ_k w_k G_k) v + Σ_k w_k (p_k − G_k r_k)
        offset = pos - (glob @ joints.unsqueeze(-1)).squeeze(-1)  # (B, J, 3)
        affine = torch.cat([glob.flatten(2), offset], -1)  # (B, J, 12)
        blended = self.blend_weights[sel] @ affine  # (B, V, 12)
        linear = blended[..., :9].unflatten(-1, (3, 3))
        moved = (linear @ rest.unsqueeze(-1)).squeeze(-1) + blended[..., 9:]
        return moved, pos
