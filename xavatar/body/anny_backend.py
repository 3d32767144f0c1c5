"""Anny backend: the open, offline default body model (``anny`` on PyPI, Apache-2.0 / CC0).

We use Anny's rig with a **jaw bone** (105 bones: the default "anny" rig minus the removal of
``jaw``, procrustes bone orientation), 52 facial actions as the expression ψ and the six
phenotype parameters as the shape.  Anny is Z-up with the face along −Y; everything leaving
this module is rotated into the xavatar frame (Y-up, +Z forward) by R_x(−90°).

Building the Anny model data takes ~50 s and ~1.9 GB RAM the first time; we then store a
float32 copy (~46 MB) in the xavatar cache (``$XAVATAR_CACHE_DIR`` or ``~/.cache/xavatar``)
and later loads take well under a second.  Anny's own ~0.8 GB of build intermediates go to a
temporary directory that is deleted afterwards.
"""

import contextlib
import copy
import fcntl
import io
import logging
import math
import os
import shutil
import tempfile
from functools import lru_cache
from pathlib import Path

import torch
from torch import Tensor

from xavatar.body import lbs
from xavatar.body.base import BodyModel, BodyParams
from xavatar.body.parts import ANNY_BONE_GROUPS, PartLabel
from xavatar.errors import BodyModelError
from xavatar.io import cache_dir

log = logging.getLogger(__name__)

#: Anny world (Z-up, −Y forward) → xavatar world (Y-up, +Z forward): R_x(−90°).
ANNY_TO_XAVATAR = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

#: Star pose: each upper leg is rotated outward about the forward axis by this angle; with
#: Anny's A-pose legs (~5° from vertical) the legs end up ~30° from vertical, like SMPL-X's π/6.
STAR_LEG_ANGLE = math.radians(25.0)
#: Jaw opening of the canonical pose (rad, about +X), the value X-Avatar uses for SMPL-X.
CANONICAL_JAW_ANGLE = 0.2

_CACHE_FORMAT = 1
_HAND_PREFIXES = ("finger", "metacarpal")


def _jaw_rig():
    from anny.models.model_data import (
        _ANNY_RIG_MODIFIERS,
        RigConfig,
        _bones_to_remove_from_modifiers,
    )

    removed = _bones_to_remove_from_modifiers(list(_ANNY_RIG_MODIFIERS)) - {"jaw"}
    return RigConfig(
        base_rig="anny",
        bone_orientation="procrustes",
        root_identity_orientation=False,
        bones_to_remove=frozenset(removed),
    )


def _model_file() -> Path:
    import anny

    return cache_dir() / f"anny-{anny.__version__}-jawrig-facial52-f32-v{_CACHE_FORMAT}.safetensors"


def ensure_anny_model_file() -> Path:
    """Build (once, ~50 s) and cache Anny's jaw-rig model data; return the cached file.

    Safe to call from several processes at once: a file lock lets one build while others wait.
    """
    path = _model_file()
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.exists():
            return path
        log.info("building the Anny body model once (~50 s, ~2 GB RAM); cached in %s", path.parent)
        import anny
        import anny.paths

        build_dir = Path(tempfile.mkdtemp(prefix="anny-build-", dir=path.parent))
        previous = anny.paths.get_anny_cache_path()
        try:
            anny.paths.set_anny_cache_path(build_dir)
            with contextlib.redirect_stdout(io.StringIO()):  # Warp prints a banner on CPU
                model = anny.Anny(rig=_jaw_rig(), facial_actions="all", skinning_method="lbs")
            data = model.to(torch.float32).to_model_data()
            tmp = path.with_suffix(".tmp")
            data.save_safetensors(str(tmp))
            os.replace(tmp, path)
        finally:
            anny.paths.set_anny_cache_path(previous)
            shutil.rmtree(build_dir, ignore_errors=True)
    return path


@lru_cache(maxsize=2)
def _load_anny(path: str):
    import anny
    from anny.models.model_data import ModelData

    try:
        data = ModelData.load_safetensors(path)
    except Exception as exc:  # corrupt / truncated cache file
        raise BodyModelError(
            f"cannot read the cached Anny model {path} ({exc}); delete it to rebuild"
        ) from exc
    with contextlib.redirect_stdout(io.StringIO()):
        model = anny.Anny.from_model_data(
            data,
            skinning_method="lbs",
            pose_parameterization="local-bone-world",
            bone_orientation="procrustes",
            root_identity_orientation=False,
        )
    return model.to(torch.float32)


def anny_part_labels(model) -> Tensor:
    """Per-vertex part labels (V,) for an Anny model (topology "anny").

    From Anny's UV segmentation: hand.L / hand.R → hands; eyes, eye and mouth cavities and the
    tongue → eyes/mouth; the "head" segment (face + scalp + ears + upper neck) is split into
    face = the part in front of a coronal plane 5 cm behind the eyes, below a hairline 7 cm
    above the eyes and above the mouth's lowest point minus 4 cm; the rest (scalp, ears, neck)
    is body.  A vertex shared by
    faces of several segments takes the highest of body < face < hands < eyes/mouth.
    """
    from anny.face_segmentation import get_face_segmentation_mask

    faces = model.faces
    rest = model()["rest_vertices"][0].detach()  # anny frame: z up, −y forward
    labels = torch.zeros(rest.shape[0], dtype=torch.long)

    def vertices_of(*segments: str) -> Tensor:
        mask = torch.zeros(faces.shape[0], dtype=torch.bool)
        for s in segments:
            mask |= get_face_segmentation_mask(model, [s]).to(torch.bool)
        return torch.unique(faces[mask])

    eyes_mouth = vertices_of(
        "eye_front.L", "eye_front.R", "eye_back.L", "eye_back.R",
        "eye_cavity.L", "eye_cavity.R", "mouth_cavity", "tongue",
    )  # fmt: skip
    head = vertices_of("head")
    eye_y = rest[vertices_of("eye_front.L", "eye_front.R"), 1].mean()
    chin_z = rest[vertices_of("mouth_cavity"), 2].min() - 0.04
    brow_z = rest[vertices_of("eye_front.L", "eye_front.R"), 2].mean() + 0.07
    front = head[
        (rest[head, 1] < eye_y + 0.05) & (rest[head, 2] > chin_z) & (rest[head, 2] < brow_z)
    ]
    labels[front] = PartLabel.FACE
    labels[vertices_of("hand.L")] = PartLabel.LEFT_HAND
    labels[vertices_of("hand.R")] = PartLabel.RIGHT_HAND
    labels[eyes_mouth] = PartLabel.EYES_MOUTH
    return labels


@lru_cache(maxsize=2)
def _cached_part_labels(path: str) -> Tensor:
    return anny_part_labels(_load_anny(path))


def _part_labels(path: str) -> Tensor:
    return _cached_part_labels(path).clone()  # each model owns its labels


class AnnyBody(BodyModel):
    """Anny with a jaw bone, in the xavatar frame.

    Args:
        phenotype: (6,) subject shape in [0, 1]: gender (0 male … 1 female), age, muscle,
            weight, height, proportions.  Default 0.5 each.
    Pose layout: ``body_pose`` = the 63 bones that are not root, jaw, eyes or finger/metacarpal
    bones (wrists, toes and twist bones included), in bone-index order; each hand = its 19
    finger/metacarpal bones; ``expression`` = the 52 ARKit facial actions (0 … 1).
    """

    name = "anny"
    expression_range = (-1.0, 2.0)
    expression_hint = " (Anny facial-action weights, nominally 0 … 1)"
    expression_fit_range = (-0.5, 1.5)  # a wall at 0 and 1 would trap the many actions at 0

    def __init__(self, phenotype: Tensor | None = None) -> None:
        super().__init__()
        path = str(ensure_anny_model_file())
        # A private copy (a registered submodule), so .to(device/dtype) never leaks into the cache.
        self._anny = copy.deepcopy(_load_anny(path))
        m = self._anny
        self.bone_names = list(m.bone_labels)
        self.parents = [int(p) for p in m.bone_parents]
        self.phenotype_labels = list(m.phenotype_labels)
        self.expression_labels = list(m.facial_action_labels)
        index = {n: i for i, n in enumerate(self.bone_names)}
        is_hand = [n.startswith(_HAND_PREFIXES) for n in self.bone_names]
        self.body_bones = [
            i for i, n in enumerate(self.bone_names)
            if i != 0 and not is_hand[i] and n not in ("jaw", "eye.L", "eye.R")
        ]  # fmt: skip
        self.left_hand_bones = [
            i for i, n in enumerate(self.bone_names) if is_hand[i] and n.endswith(".L")
        ]
        self.right_hand_bones = [
            i for i, n in enumerate(self.bone_names) if is_hand[i] and n.endswith(".R")
        ]
        self.jaw_bone = index["jaw"]
        self.eye_bones = [index["eye.L"], index["eye.R"]]
        self.n_body = len(self.body_bones)
        self.n_hand = len(self.left_hand_bones)
        self.n_expression = len(self.expression_labels)
        self.n_shape = len(self.phenotype_labels)
        self.register_buffer("_to_xavatar", ANNY_TO_XAVATAR.clone(), persistent=False)
        self._register_topology(
            faces=m.faces,
            skinning_weights=m.dense_vertex_bone_weights.to(torch.float32),
            part_labels=_part_labels(path),
            bone_groups={g: [index[n] for n in names] for g, names in ANNY_BONE_GROUPS.items()},
        )
        if phenotype is None:
            phenotype = torch.full((self.n_shape,), 0.5)
        phenotype = torch.as_tensor(phenotype, dtype=torch.float32).reshape(-1)
        self._check_phenotype(phenotype.reshape(1, -1))
        self._finish_init(phenotype)

    def _check_phenotype(self, shape: Tensor) -> None:
        if shape.shape[-1] != len(self.phenotype_labels):
            raise BodyModelError(
                f"anny phenotype must have {len(self.phenotype_labels)} values "
                f"({', '.join(self.phenotype_labels)}), got {shape.shape[-1]}"
            )
        if not bool(torch.isfinite(shape).all()) or shape.min() < 0 or shape.max() > 1:
            raise BodyModelError("anny phenotype values must be finite and in [0, 1]")

    def check_params(self, params: BodyParams) -> BodyParams:
        super().check_params(params)
        if params.shape is not None:
            self._check_phenotype(params.shape)
        return params

    def canonical_params(self, batch_size: int = 1) -> BodyParams:
        p = self.zero_params(batch_size)
        body = p.body_pose.view(batch_size, self.n_body, 3)
        body[:, self.body_bones.index(self.bone_names.index("upperleg01.L")), 2] = STAR_LEG_ANGLE
        body[:, self.body_bones.index(self.bone_names.index("upperleg01.R")), 2] = -STAR_LEG_ANGLE
        p.jaw_pose[:, 0] = CANONICAL_JAW_ANGLE
        return p

    def local_rotations(self, params: BodyParams) -> Tensor:
        """Per-bone axis-angle (B, J, 3) in xavatar world axes, assembled from the fields."""
        b = params.batch_size
        aa = params.global_orient.new_zeros(b, self.num_bones, 3)
        aa[:, 0] = params.global_orient
        aa[:, self.body_bones] = params.body_pose.view(b, -1, 3)
        aa[:, self.left_hand_bones] = params.left_hand_pose.view(b, -1, 3)
        aa[:, self.right_hand_bones] = params.right_hand_pose.view(b, -1, 3)
        aa[:, self.jaw_bone] = params.jaw_pose
        aa[:, self.eye_bones] = params.eye_pose.view(b, 2, 3)
        return aa

    def _native(self, params: BodyParams) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        m = self._anny
        b = params.batch_size
        shape = self.subject_shape if params.shape is None else params.shape
        identity = torch.eye(4, dtype=shape.dtype, device=shape.device).expand(
            1, self.num_bones, 4, 4
        )
        _, pheno, local_changes, facial = m.get_tensor_inputs(
            identity, shape.expand(b, -1), None, params.expression
        )
        coeffs = m._get_phenotype_blendshape_coefficients(pheno, local_changes, facial)
        rest = m.get_rest_model(coeffs)
        rest_poses = rest["rest_bone_poses"]  # (B, J, 4, 4), anny frame
        # Anny's "local-bone-world" deltas rotate about each bone head in the bone's rest axes;
        # ours are in world axes (xavatar frame): R_local = (C P)ᵀ R (C P).
        c = self._to_xavatar
        frames = c @ rest_poses[..., :3, :3]
        rot = lbs.axis_angle_to_matrix(self.local_rotations(params))
        local_rot = frames.transpose(-1, -2) @ rot @ frames
        # The root delta's translation is also read in the root's rest axes: d = (C P_0)ᵀ t.
        transl = (frames[:, 0].transpose(-1, -2) @ params.transl.unsqueeze(-1)).squeeze(-1)
        local = lbs.make_transform(local_rot, torch.zeros_like(rest_poses[..., :3, 3]))
        local[:, 0, :3, 3] = transl
        transforms, bone_poses = m.get_bone_transforms(local, rest_poses, "local-bone-world")
        vertices = m.get_skinned_vertices(
            bone_transforms=transforms, rest_vertices=rest["rest_vertices"].expand(b, -1, -1)
        )
        to_x = c.T  # row vectors: v_x = v_a Cᵀ
        return (
            vertices @ to_x,
            rest["rest_vertices"].expand(b, -1, -1) @ to_x,
            lbs.conjugate(transforms, c),
            bone_poses[..., :3, 3] @ to_x,
        )
