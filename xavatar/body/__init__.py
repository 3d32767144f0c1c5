"""Body models: one interface (:class:`BodyModel`), two backends (Anny default, SMPL-X).

>>> from xavatar.body import create_body_model
>>> body = create_body_model("anny")            # offline, no files needed
>>> out = body(body.canonical_params())          # BodyOutput, xavatar frame (Y up, +Z forward)
"""

from pathlib import Path

from torch import Tensor

from xavatar.body.base import BodyModel, BodyOutput, BodyParams
from xavatar.body.parts import BONE_GROUP_NAMES, PART_NAMES, PartLabel
from xavatar.errors import BodyModelError

BODY_MODELS = ("anny", "smplx")

__all__ = [
    "BODY_MODELS",
    "BONE_GROUP_NAMES",
    "PART_NAMES",
    "BodyModel",
    "BodyOutput",
    "BodyParams",
    "PartLabel",
    "create_body_model",
]


def create_body_model(
    name: str = "anny",
    body_model_dir: str | Path | None = None,
    gender: str = "neutral",
    shape: Tensor | None = None,
) -> BodyModel:
    """Build a body model by name.

    Args:
        name: "anny" (default, offline) or "smplx" (needs ``body_model_dir``).
        body_model_dir: folder with ``SMPLX_<GENDER>.npz`` (SMPL-X only).
        gender: SMPL-X model gender (neutral | male | female).
        shape: subject shape — SMPL-X betas (10,) or Anny phenotype (6,).
    """
    if name == "anny":
        if body_model_dir is not None:
            raise BodyModelError("--body-model-dir is only used with the smplx body model")
        from xavatar.body.anny_backend import AnnyBody

        return AnnyBody(phenotype=shape)
    if name == "smplx":
        from xavatar.body.smplx_backend import SMPLXBody

        return SMPLXBody(body_model_dir, gender=gender, betas=shape)
    raise BodyModelError(f"unknown body model {name!r}; choose from {', '.join(BODY_MODELS)}")
