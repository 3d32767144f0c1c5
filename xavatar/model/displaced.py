"""The SMPLX+D baseline of X-Avatar (seed §4): the body model plus one per-vertex offset.

The offsets live in the backend's rest space, so they follow every pose through the body
model's own skinning (pose correctives included): posed vertex ``v_i(θ) + R_i(θ) d_i`` with
``R_i = Σ_j w_ij R_j`` the blended rest → posed rotation.  The surface can only move with the
body: no pose-dependent cloth, no geometry that is not a displacement of a body vertex — the
limits the paper's comparison shows.  Fitting (mean offset over the training scans) lives in
:mod:`xavatar.train.displacements`.
"""

from torch import Tensor, nn

from xavatar.body import lbs
from xavatar.body.base import BodyModel, BodyParams


def vertex_rotations(body: BodyModel, rest_transforms: Tensor) -> Tensor:
    """Blended rest → posed linear parts of every vertex, (B, V, 3, 3).

    rest_transforms: (B, J, 4, 4) as ``BodyOutput.rest_transforms``.
    """
    return lbs.blend_transforms(body.skinning_weights, rest_transforms)[..., :3, :3]


class DisplacedBody(nn.Module):
    """Body model + rest-space vertex offsets (V, 3) + vertex colours (V, 3) in [0, 1]."""

    def __init__(self, body: BodyModel, offsets: Tensor, colors: Tensor) -> None:
        super().__init__()
        v = body.num_vertices
        if offsets.shape != (v, 3) or colors.shape != (v, 3):
            raise ValueError(f"offsets and colours must be ({v}, 3) for this body model")
        self.body = body
        self.register_buffer("offsets", offsets.float())
        self.register_buffer("colors", colors.float())

    @property
    def faces(self) -> Tensor:
        return self.body.faces

    def forward(self, params: BodyParams) -> Tensor:
        """Posed, displaced vertices (B, V, 3) in the motion's world frame."""
        out = self.body(params)
        rot = vertex_rotations(self.body, out.rest_transforms)
        return out.vertices + (rot @ self.offsets[None, :, :, None]).squeeze(-1)
