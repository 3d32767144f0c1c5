"""SMPL-X backend through the ``smplx`` package, with model files the user supplies.

``--body-model-dir D`` must contain ``SMPLX_<GENDER>.npz`` (or ``.pkl``), directly or in
``D/smplx/``.  Optional, next to it: the X-Avatar part-label file
``non_watertight_<gender>_vertex_labels.pkl`` (keys body, face, left_hand, right_hand,
eyes_mouth → vertex indices); without it, labels are derived from the skinning weights (see
:func:`labels_from_weights`).

Hand poses follow the X-Humans files: 45-D axis-angle relative to the SMPL-X hand mean
(``flat_hand_mean=False``), so the canonical flat hand is ``-hands_mean``.

Model and label files are read without running code (:mod:`xavatar.safeload`): ``.pkl`` files
may hold only arrays, plain containers and scipy.sparse matrices, and the object arrays of an
``.npz`` (e.g. ``joint2num``) are vetted the same way, because the ``smplx`` package re-reads the
whole file with pickle (numpy's pickle-allowing mode) after our checks.
"""

import contextlib
import io
import logging
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from xavatar.body.base import BodyModel, BodyParams
from xavatar.body.parts import SMPLX_BONE_GROUPS, PartLabel
from xavatar.errors import BodyModelError
from xavatar.safeload import check_npz_pickles, load_pickle

log = logging.getLogger(__name__)

N_JOINTS = 55
N_BETAS = 10
N_EXPRESSION = 10
#: name → (expected shape with None for "any", as in the official SMPL-X v1.1 files)
REQUIRED_ARRAYS: dict[str, tuple[int | None, ...]] = {
    "v_template": (None, 3),
    "f": (None, 3),
    "J_regressor": (N_JOINTS, None),
    "weights": (None, N_JOINTS),
    "kintree_table": (2, N_JOINTS),
    "shapedirs": (None, 3, None),
    "posedirs": (None, 3, 9 * (N_JOINTS - 1)),
    "hands_componentsl": (45, 45),
    "hands_componentsr": (45, 45),
    "hands_meanl": (45,),
    "hands_meanr": (45,),
    "lmk_faces_idx": (None,),
    "lmk_bary_coords": (None, 3),
}
GENDERS = ("neutral", "male", "female")


def find_smplx_file(body_model_dir: str | Path | None, gender: str = "neutral") -> Path:
    """Locate the SMPL-X model file, or raise a one-line :class:`BodyModelError`."""
    if body_model_dir is None:
        raise BodyModelError(
            "SMPL-X needs --body-model-dir pointing at the folder with SMPLX_NEUTRAL.npz "
            "(licensed files from smpl-x.is.tue.mpg.de; they cannot be shipped)"
        )
    if gender not in GENDERS:
        raise BodyModelError(f"unknown SMPL-X gender {gender!r}; choose from {GENDERS}")
    root = Path(body_model_dir)
    if not root.exists():
        raise BodyModelError(f"--body-model-dir {root} does not exist")
    if root.is_file():
        return root
    names = [f"SMPLX_{gender.upper()}.npz", f"SMPLX_{gender.upper()}.pkl"]
    for folder in (root, root / "smplx"):
        for name in names:
            if (folder / name).is_file():
                return folder / name
    raise BodyModelError(f"no SMPL-X model file in {root}: expected {names[0]} (or .pkl)")


def _sparse_globals() -> dict[str, object]:
    """The extra pickle globals of the official SMPL-X ``.pkl`` files: their J_regressor is a
    scipy.sparse matrix (module paths of old and new scipy).  Protocol-0/1 pickles rebuild
    class instances through ``copy_reg._reconstructor(cls, object, state)``, which only calls
    ``object.__new__`` on an already admitted class."""
    import copyreg

    import scipy.sparse as sp

    names = {
        f"scipy.sparse.{module}.{cls}": getattr(sp, cls)
        for cls in ("csc_matrix", "csr_matrix", "coo_matrix")
        for module in (cls[:3], "_" + cls[:3])
    }
    return names | {"copy_reg._reconstructor": copyreg._reconstructor, "__builtin__.object": object}


def _read_model_file(path: Path) -> dict:
    """The arrays of an SMPL-X ``.pkl`` / ``.npz`` as a dict (only REQUIRED_ARRAYS of an .npz)."""
    if path.suffix == ".pkl":
        return load_pickle(path, error=BodyModelError, extra_allowed=_sparse_globals())
    try:
        npz = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise BodyModelError(f"{path} is not a readable SMPL-X model file ({exc})") from exc
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise BodyModelError(f"{path} is not an SMPL-X model file (no arrays inside)")
    with npz:
        # the official files hold object arrays we never use (joint2num, part2num): read only
        # the needed keys, but vet every embedded pickle since smplx loads them all
        check_npz_pickles(path, error=BodyModelError)
        raw = {}
        for key in REQUIRED_ARRAYS:
            if key in npz.files:
                try:
                    raw[key] = npz[key]
                except Exception as exc:
                    raise BodyModelError(f"{path}: cannot read {key!r} ({exc})") from exc
        return raw


def load_smplx_arrays(path: Path) -> dict[str, np.ndarray]:
    """Read and validate an SMPL-X model file; one-line errors for missing keys/bad shapes."""
    raw = _read_model_file(path)
    if not isinstance(raw, dict):
        raise BodyModelError(f"{path} is not an SMPL-X model file (no arrays inside)")
    arrays = {}
    for key, shape in REQUIRED_ARRAYS.items():
        if key not in raw:
            raise BodyModelError(f"{path} is not a valid SMPL-X model file: missing {key!r}")
        try:
            value = np.asarray(raw[key].toarray() if hasattr(raw[key], "toarray") else raw[key])
        except Exception as exc:
            raise BodyModelError(f"{path}: cannot read {key!r} ({exc})") from exc
        if not np.issubdtype(value.dtype, np.number):
            raise BodyModelError(f"{path} is not a valid SMPL-X model file: {key} is not numeric")
        if not np.isfinite(value).all():
            raise BodyModelError(f"{path} contains NaN/inf values in {key}")
        if value.ndim != len(shape) or any(
            s is not None and s != d for s, d in zip(shape, value.shape, strict=True)
        ):
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise BodyModelError(
                f"{path} is not a valid SMPL-X model file: {key} has shape "
                f"{value.shape}, expected {want}"
            )
        arrays[key] = value
    n_verts = arrays["v_template"].shape[0]
    for key in ("weights", "shapedirs", "posedirs"):
        if arrays[key].shape[0] != n_verts:
            raise BodyModelError(
                f"{path}: {key} has {arrays[key].shape[0]} vertices, v_template {n_verts}"
            )
    if arrays["shapedirs"].shape[2] < N_BETAS + N_EXPRESSION:
        raise BodyModelError(f"{path}: shapedirs needs ≥ 20 components (10 shape + 10 expression)")
    faces = arrays["f"]
    if not np.issubdtype(faces.dtype, np.integer) or faces.min() < 0 or faces.max() >= n_verts:
        raise BodyModelError(f"{path}: faces must be integer vertex indices in 0..{n_verts - 1}")
    parents = arrays["kintree_table"][0].astype(np.int64)
    parents[0] = -1
    if any(not -1 <= p < i for i, p in enumerate(parents) if i):
        raise BodyModelError(f"{path}: kinematic tree must list each parent before its child")
    return arrays


def labels_from_weights(weights: Tensor, canonical_vertices: Tensor, joints: Tensor) -> Tensor:
    """Part labels from skinning weights when no label file is given (an approximation).

    hands: argmax bone in the wrist + finger joints; eyes/mouth: argmax bone is an eye;
    face: argmax bone is head or jaw and the vertex is in front of the head joint (z) and above
    the jaw joint minus 4 cm; everything else body.
    """
    top = weights.argmax(-1)
    labels = torch.zeros_like(top)
    head, jaw = joints[15], joints[22]
    front = (canonical_vertices[:, 2] > head[2]) & (canonical_vertices[:, 1] > jaw[1] - 0.04)
    labels[(torch.isin(top, torch.tensor([15, 22]))) & front] = PartLabel.FACE
    labels[torch.isin(top, torch.tensor(SMPLX_BONE_GROUPS["left_hand"]))] = PartLabel.LEFT_HAND
    labels[torch.isin(top, torch.tensor(SMPLX_BONE_GROUPS["right_hand"]))] = PartLabel.RIGHT_HAND
    labels[torch.isin(top, torch.tensor([23, 24]))] = PartLabel.EYES_MOUTH
    return labels


def load_label_file(path: Path, n_vertices: int) -> Tensor:
    """Read an X-Avatar ``*_vertex_labels.pkl`` into per-vertex labels (V,)."""
    raw = load_pickle(path, error=BodyModelError)
    if not isinstance(raw, dict):
        raise BodyModelError(f"part-label file {path} must hold a dict of index lists")
    labels = torch.zeros(n_vertices, dtype=torch.long)
    for key, lab in (
        ("face", PartLabel.FACE),
        ("left_hand", PartLabel.LEFT_HAND),
        ("right_hand", PartLabel.RIGHT_HAND),
        ("eyes_mouth", PartLabel.EYES_MOUTH),
    ):
        if key not in raw:
            raise BodyModelError(f"part-label file {path} has no {key!r} entry")
        arr = np.asarray(raw[key]).reshape(-1)
        if arr.dtype == bool and arr.size == n_vertices:  # a per-vertex mask
            arr = np.nonzero(arr)[0]
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            raise BodyModelError(f"part-label file {path}: {key} must list integer vertex indices")
        idx = torch.as_tensor(arr.astype(np.int64), dtype=torch.long)
        if idx.numel() and (idx.min() < 0 or idx.max() >= n_vertices):
            raise BodyModelError(
                f"part-label file {path}: {key} indices outside 0..{n_vertices - 1}"
            )
        labels[idx] = lab
    return labels


class SMPLXBody(BodyModel):
    """SMPL-X (55 joints, 10 betas, 10 expression coefficients), already in the xavatar frame.

    Args:
        body_model_dir: folder (or file) with the SMPL-X model.
        gender: neutral | male | female.
        betas: (10,) subject shape; default zeros.
    """

    name = "smplx"
    n_body = 21
    n_hand = 15
    n_expression = N_EXPRESSION
    n_shape = N_BETAS
    expression_range = (-10.0, 10.0)
    expression_hint = " (SMPL-X expression coefficients, typically within ±5)"
    shape_range = (-10.0, 10.0)
    shape_hint = " (SMPL-X betas, typically within ±5)"

    def __init__(
        self,
        body_model_dir: str | Path | None,
        gender: str = "neutral",
        betas: Tensor | None = None,
    ) -> None:
        super().__init__()
        import smplx
        from smplx.joint_names import JOINT_NAMES

        path = find_smplx_file(body_model_dir, gender)
        arrays = load_smplx_arrays(path)
        # safe: smplx re-reads the file with pickle / allow_pickle=True, but load_smplx_arrays
        # has just vetted every pickle in it with the restricted unpickler (xavatar.safeload)
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # smplx prints warnings to stdout
                self._smplx = smplx.SMPLX(
                    str(path), gender=gender, ext=path.suffix[1:], use_pca=False,
                    flat_hand_mean=False, num_betas=N_BETAS, num_expression_coeffs=N_EXPRESSION,
                )  # fmt: skip
        except Exception as exc:
            raise BodyModelError(f"smplx could not load {path}: {exc}") from exc
        self._smplx.requires_grad_(False)
        self.model_file = path
        self.gender = gender
        self.bone_names = list(JOINT_NAMES[:N_JOINTS])
        parents = arrays["kintree_table"][0].astype(np.int64).copy()
        parents[0] = -1
        self.parents = [int(p) for p in parents]
        weights = torch.as_tensor(arrays["weights"], dtype=torch.float32)
        self.register_buffer(
            "_hands_mean",
            torch.cat([self._smplx.left_hand_mean, self._smplx.right_hand_mean]).float(),
            persistent=False,
        )
        labels_file = path.parent / f"non_watertight_{gender}_vertex_labels.pkl"
        self._labels_file = labels_file if labels_file.is_file() else None
        self._register_topology(
            faces=torch.as_tensor(arrays["f"].astype(np.int64)),
            skinning_weights=weights,
            part_labels=torch.zeros(weights.shape[0], dtype=torch.long),  # set below
            bone_groups={g: list(idx) for g, idx in SMPLX_BONE_GROUPS.items()},
        )
        shape = (
            torch.zeros(N_BETAS) if betas is None else torch.as_tensor(betas, dtype=torch.float32)
        )
        if shape.numel() != N_BETAS or not bool(torch.isfinite(shape).all()):
            raise BodyModelError(f"SMPL-X betas must be {N_BETAS} finite values")
        self._finish_init(shape.reshape(-1))
        if self._labels_file is not None:
            self.part_labels = load_label_file(self._labels_file, self.num_vertices)
        else:
            self.part_labels = labels_from_weights(
                weights, self.canonical_vertices, self.canonical_joints
            )

    @property
    def hands_mean(self) -> Tensor:
        """(90,) left then right SMPL-X hand mean pose (hand poses here are relative to it)."""
        return self._hands_mean

    def canonical_params(self, batch_size: int = 1) -> BodyParams:
        p = self.zero_params(batch_size)
        p.body_pose[:, 2] = torch.pi / 6  # left hip roll
        p.body_pose[:, 5] = -torch.pi / 6  # right hip roll
        p.jaw_pose[:, 0] = 0.2
        flat = -self._hands_mean
        p.left_hand_pose[:] = flat[:45]
        p.right_hand_pose[:] = flat[45:]
        return p

    def _native(self, params: BodyParams) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        from smplx.lbs import batch_rigid_transform, batch_rodrigues, blend_shapes, vertices2joints

        m = self._smplx
        b = params.batch_size
        betas = (self.subject_shape if params.shape is None else params.shape).expand(b, -1)
        out = m(
            betas=betas, global_orient=params.global_orient, body_pose=params.body_pose,
            left_hand_pose=params.left_hand_pose, right_hand_pose=params.right_hand_pose,
            jaw_pose=params.jaw_pose, leye_pose=params.eye_pose[:, :3],
            reye_pose=params.eye_pose[:, 3:], expression=params.expression,
            transl=params.transl, return_full_pose=True,
        )  # fmt: skip
        # smplx returns no bone transforms: recompute them with its own lbs building blocks.
        rot = batch_rodrigues(out.full_pose.reshape(-1, 3)).view(b, N_JOINTS, 3, 3)
        shape_components = torch.cat([betas, params.expression], dim=-1)
        shapedirs = torch.cat([m.shapedirs, m.expr_dirs], dim=-1)
        v_shaped = m.v_template + blend_shapes(shape_components, shapedirs)
        rest_joints = vertices2joints(m.J_regressor, v_shaped)
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        pose_feature = (rot[:, 1:] - eye).reshape(b, -1)
        rest_vertices = v_shaped + (pose_feature @ m.posedirs).view(b, -1, 3)
        joints, transforms = batch_rigid_transform(rot, rest_joints, m.parents, dtype=rot.dtype)
        transforms = transforms.clone()
        transforms[:, :, :3, 3] += params.transl[:, None]
        joints = joints + params.transl[:, None]
        return out.vertices, rest_vertices, transforms, joints
