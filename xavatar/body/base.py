"""The body-model interface shared by every layer of xavatar.

Frame: every tensor returned here lives in the **xavatar world frame** — metres, +Y up,
+Z forward (the subject faces +Z), +X the subject's left.  This is the SMPL-X / X-Humans
convention; backends in another frame (Anny is Z-up, −Y forward) convert on the way out.

Two kinds of bone transforms are returned:

* ``rest_transforms`` A_i: rest pose → posed, exactly what the backend's own skinning applies to
  its rest-space vertices (``rest_vertices``, which already carry shape, expression and pose
  correctives).  ``LBS(rest_vertices, W, A) == vertices`` up to float round-off.
* ``bone_transforms`` B_i = A_i · A_c,i⁻¹: canonical star pose → posed, the transforms of
  SNARF-style forward skinning ``x_d = Σ_i w_i(x_c) B_i x_c``.  LBS of the canonical vertices
  with B reproduces the posed vertices except where LBS itself is not invertible (vertices
  whose weights straddle bones that the star pose moves differently — hips and jaw — and
  pose correctives / expressions, which a canonical-space field models instead).  See
  ``docs/body-models.md`` for measured numbers.
"""

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor, nn

from xavatar.body import lbs
from xavatar.body.parts import BONE_GROUP_NAMES
from xavatar.errors import BodyModelError
from xavatar.validate import check_axis_angles, check_tensor

#: Rotation fields of :class:`BodyParams` (axis-angle, radians, 3 values per joint).
ROTATION_FIELDS = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose",
                   "jaw_pose", "eye_pose")  # fmt: skip
#: Largest accepted rotation of one joint (rad).  Real captures (AMASS, X-Humans) stay within
#: 2π; anything beyond 4π is a unit mix-up (degrees) or garbage.
MAX_JOINT_ANGLE = 4 * math.pi
#: Largest accepted root translation per axis (m): captures move a few metres; millimetres
#: passed as metres land far beyond.
MAX_TRANSLATION = 100.0


@dataclass
class BodyParams:
    """Per-frame body-model parameters, batched over B frames (axis-angle in radians).

    Rotations are local joint rotations expressed in the axes of the rest pose's world frame
    (the SMPL-X convention), composed down the kinematic tree.  Sizes depend on the backend
    (``BodyModel.param_shapes``):

    ============== ======================= ====================================
    field          shape                   meaning
    ============== ======================= ====================================
    global_orient  (B, 3)                  root rotation about the root joint
    transl         (B, 3)                  root translation, metres
    body_pose      (B, 3·n_body)           body joints (θ_b, the conditioning pose)
    left_hand_pose (B, 3·n_hand)           left-hand joints
    right_hand_pose(B, 3·n_hand)           right-hand joints
    jaw_pose       (B, 3)                  jaw joint
    eye_pose       (B, 6)                  left eye, right eye
    expression     (B, n_expr)             ψ: SMPL-X expression PCs / Anny facial actions
    shape          (B, n_shape) or None    β / Anny phenotype; None = the model's subject shape
    ============== ======================= ====================================
    """

    global_orient: Tensor
    transl: Tensor
    body_pose: Tensor
    left_hand_pose: Tensor
    right_hand_pose: Tensor
    jaw_pose: Tensor
    eye_pose: Tensor
    expression: Tensor
    shape: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.global_orient.shape[0]

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None):
        return BodyParams(
            **{
                f.name: None
                if getattr(self, f.name) is None
                else getattr(self, f.name).to(device=device, dtype=dtype)
                for f in fields(self)
            }
        )

    def __getitem__(self, index) -> "BodyParams":
        """Select frames: ``params[2:5]`` or ``params[[0, 3]]``."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                out[f.name] = None
            else:
                picked = value[index]
                out[f.name] = picked.unsqueeze(0) if picked.ndim == 1 else picked
        return BodyParams(**out)

    @staticmethod
    def cat(items: list["BodyParams"]) -> "BodyParams":
        out = {}
        for f in fields(BodyParams):
            values = [getattr(p, f.name) for p in items]
            if all(v is None for v in values):
                out[f.name] = None
            elif any(v is None for v in values):
                raise BodyModelError(f"cannot concatenate BodyParams with and without {f.name}")
            else:
                out[f.name] = torch.cat(values)
        return BodyParams(**out)

    def as_dict(self) -> dict[str, Tensor | None]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class BodyOutput:
    """Posed body, all in the xavatar world frame.

    ================ ============= ==================================================
    field            shape         meaning
    ================ ============= ==================================================
    vertices         (B, V, 3)     posed vertices, as the backend computes them
    joints           (B, J, 3)     posed joint (bone-head) positions
    bone_transforms  (B, J, 4, 4)  canonical star pose → posed (SNARF's B_i)
    rest_transforms  (B, J, 4, 4)  backend rest pose → posed (backend's own LBS)
    rest_vertices    (B, V, 3)     rest-pose vertices incl. shape, expression, correctives
    ================ ============= ==================================================
    """

    vertices: Tensor
    joints: Tensor
    bone_transforms: Tensor
    rest_transforms: Tensor
    rest_vertices: Tensor


class BodyModel(nn.Module, ABC):
    """A parametric body model with a canonical star pose, part labels and bone groups.

    Subclasses fill the topology attributes in ``__init__`` and implement :meth:`_native`;
    everything else (canonical pose, transforms relative to it, conditioning, validation) is
    shared here so that every backend behaves the same.

    Attributes (V vertices, F faces, J bones):
        name: backend name ("anny" or "smplx").
        bone_names: list of J names; parents: list of J parent indices (-1 = root).
        faces: (F, 3) long.  skinning_weights: (V, J), rows sum to 1.
        part_labels: (V,) long, values of :class:`PartLabel`.
        bone_groups: {group name: (K,) long bone indices} for ``BONE_GROUP_NAMES``.
        canonical_vertices (V, 3), canonical_joints (J, 3), canonical_rest_transforms (J, 4, 4):
            the subject-shape body in the canonical star pose.
    """

    name: str
    n_body: int
    n_hand: int
    n_expression: int
    n_shape: int
    bone_names: list[str]
    parents: list[int]
    #: Accepted range of ``expression`` values and what they are (backends set their own).
    expression_range: tuple[float, float] = (-10.0, 10.0)
    expression_hint: str = ""
    #: Where fits keep the expression: the values a face really takes (inside the range).
    expression_fit_range: tuple[float, float] = (-5.0, 5.0)
    #: Accepted range of ``shape`` values given in BodyParams (None: the backend checks them).
    shape_range: tuple[float, float] | None = None
    shape_hint: str = ""

    def __init__(self) -> None:
        super().__init__()

    # ---- to be implemented by backends -------------------------------------------------
    @abstractmethod
    def _native(self, params: BodyParams) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Run the backend: → (vertices, rest_vertices, rest_transforms, joints), xavatar frame."""

    @abstractmethod
    def canonical_params(self, batch_size: int = 1) -> BodyParams:
        """Parameters of the canonical star pose (legs ~30° apart, jaw slightly open, flat
        hands, zero expression, the subject's shape)."""

    # ---- shared -------------------------------------------------------------------------
    def _finish_init(self, subject_shape: Tensor) -> None:
        """Called by backends once topology buffers exist: validates and caches the canonical."""
        weights = self.skinning_weights
        if not torch.allclose(weights.sum(-1), torch.ones_like(weights[:, 0]), atol=1e-4):
            raise BodyModelError(f"{self.name}: skinning weights do not sum to 1")
        self.register_buffer(
            "subject_shape", subject_shape.reshape(1, -1).clone(), persistent=False
        )
        with torch.no_grad():
            out = self._native(self.canonical_params(1))
        self.register_buffer("canonical_vertices", out[0][0].clone(), persistent=False)
        self.register_buffer("canonical_rest_transforms", out[2][0].clone(), persistent=False)
        self.register_buffer("canonical_joints", out[3][0].clone(), persistent=False)

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        if hasattr(self, "canonical_rest_transforms"):  # recompute at the new precision
            with torch.no_grad():
                out = self._native(self.canonical_params(1))
            self.canonical_vertices = out[0][0].clone()
            self.canonical_rest_transforms = out[2][0].clone()
            self.canonical_joints = out[3][0].clone()
        return self

    @property
    def num_bones(self) -> int:
        return len(self.bone_names)

    @property
    def num_vertices(self) -> int:
        return self.skinning_weights.shape[0]

    @property
    def condition_dim(self) -> int:
        """Size of the conditioning vector cat(θ_b / π, ψ)."""
        return 3 * self.n_body + self.n_expression

    @property
    def param_shapes(self) -> dict[str, tuple[int]]:
        return {
            "global_orient": (3,),
            "transl": (3,),
            "body_pose": (3 * self.n_body,),
            "left_hand_pose": (3 * self.n_hand,),
            "right_hand_pose": (3 * self.n_hand,),
            "jaw_pose": (3,),
            "eye_pose": (6,),
            "expression": (self.n_expression,),
            "shape": (self.n_shape,),
        }

    def zero_params(self, batch_size: int = 1) -> BodyParams:
        """Rest pose (all rotations zero), zero expression, subject shape."""
        ref = self.skinning_weights
        return BodyParams(
            **{
                k: ref.new_zeros(batch_size, *s)
                for k, s in self.param_shapes.items()
                if k != "shape"
            },
            shape=None,
        )

    def check_params(self, params: BodyParams) -> BodyParams:
        """Validate shapes, finiteness and plausible magnitudes (joint rotations ≤ 4π rad,
        translation within ±100 m, expression and shape within the backend's ranges); raises
        :class:`BodyModelError` naming the field and the allowed range."""
        if not isinstance(params, BodyParams):
            raise BodyModelError(f"expected BodyParams, got {type(params).__name__}")
        b = params.batch_size
        for key, size in self.param_shapes.items():
            value = getattr(params, key)
            if key == "shape" and value is None:
                continue
            check_tensor(value, f"{self.name} {key}", (b, *size), error=BodyModelError)
            ref = self.skinning_weights
            if value.dtype != ref.dtype or value.device != ref.device:
                raise BodyModelError(
                    f"{self.name} {key} is {value.dtype} on {value.device} but the model is "
                    f"{ref.dtype} on {ref.device}; use params.to(device, dtype)"
                )
        self.check_magnitudes(params)
        return params

    def check_magnitudes(self, params: BodyParams) -> BodyParams:
        """Refuse absurd values (shapes and finiteness are :meth:`check_params`'s): a joint
        rotation beyond 4π rad, a translation beyond ±100 m, expression or shape values outside
        the backend's ranges.  One-line :class:`BodyModelError` naming the field and range."""
        for key in ROTATION_FIELDS:
            check_axis_angles(getattr(params, key), f"{self.name} {key}", MAX_JOINT_ANGLE,
                              error=BodyModelError)  # fmt: skip
        check_tensor(params.transl, f"{self.name} transl", (params.batch_size, 3),
                     error=BodyModelError, low=-MAX_TRANSLATION, high=MAX_TRANSLATION,
                     hint=" m (metres; millimetres given as metres?)")  # fmt: skip
        low, high = self.expression_range
        check_tensor(params.expression, f"{self.name} expression",
                     (params.batch_size, self.n_expression), error=BodyModelError, low=low,
                     high=high, hint=self.expression_hint)  # fmt: skip
        if params.shape is not None and self.shape_range is not None:
            low, high = self.shape_range
            check_tensor(params.shape, f"{self.name} shape", tuple(params.shape.shape),
                         error=BodyModelError, low=low, high=high,
                         hint=self.shape_hint)  # fmt: skip
        return params

    def condition(self, params: BodyParams) -> Tensor:
        """Conditioning vector of the geometry/texture fields, (B, 3·n_body + n_expr)."""
        return torch.cat([params.body_pose / torch.pi, params.expression], dim=-1)

    def forward(self, params: BodyParams, validate: bool = True) -> BodyOutput:
        """Pose the body.  Differentiable w.r.t. every parameter."""
        if validate:
            self.check_params(params)
        vertices, rest_vertices, rest_transforms, joints = self._native(params)
        canonical = self._canonical_rest_transforms_for(params)
        bone_transforms = rest_transforms @ lbs.invert_rigid(canonical)
        return BodyOutput(vertices, joints, bone_transforms, rest_transforms, rest_vertices)

    def _canonical_rest_transforms_for(self, params: BodyParams) -> Tensor:
        """(B|1, J, 4, 4) canonical transforms for the shape in ``params``."""
        if params.shape is None:
            return self.canonical_rest_transforms.unsqueeze(0)
        cano = self.canonical_params(params.batch_size)
        cano.shape = params.shape
        return self._native(cano)[2]

    def expression_basis(self) -> Tensor:
        """Canonical-space vertex displacement per unit expression coefficient, (E, V, 3): the
        star-pose body with expression e_k minus the one without (blend shapes are linear, so
        Σ_k ψ_k basis_k is the canonical expression offset of ψ).  Computed once per model."""
        cached = getattr(self, "_expression_basis", None)
        if cached is not None:
            return cached
        e = self.n_expression
        params = self.canonical_params(e + 1)
        params.expression[1:] = torch.eye(e, dtype=params.expression.dtype)
        with torch.no_grad():
            v = self.forward(params, validate=False).vertices
        self._expression_basis = (v[1:] - v[:1]).detach()
        return self._expression_basis

    def canonical(self, shape: Tensor | None = None) -> BodyOutput:
        """The body in the canonical star pose (bone_transforms are identities)."""
        params = self.canonical_params(1)
        if shape is not None:
            params = replace(params, shape=shape.reshape(1, -1))
        return self.forward(params)

    def group_indices(self, group: str) -> Tensor:
        if group not in BONE_GROUP_NAMES:
            raise BodyModelError(f"unknown bone group {group!r}; choose from {BONE_GROUP_NAMES}")
        return self.bone_groups[group]

    def bone_groups_by_name(self) -> dict[str, list[str]]:
        return {
            g: [self.bone_names[i] for i in idx.tolist()] for g, idx in self.bone_groups.items()
        }

    def _register_topology(
        self,
        faces: Tensor,
        skinning_weights: Tensor,
        part_labels: Tensor,
        bone_groups: dict[str, list[int]],
    ) -> None:
        self.register_buffer("faces", faces.long(), persistent=False)
        self.register_buffer("skinning_weights", skinning_weights, persistent=False)
        self.register_buffer("part_labels", part_labels.long(), persistent=False)
        for g, idx in bone_groups.items():
            self.register_buffer(
                f"_group_{g}", torch.tensor(sorted(idx), dtype=torch.long), persistent=False
            )

    @property
    def bone_groups(self) -> dict[str, Tensor]:
        """{group: (K,) long bone indices}, sorted, on the model's device."""
        return {g: getattr(self, f"_group_{g}") for g in BONE_GROUP_NAMES}
