"""One shared input validator for public entry points (hot loops skip it)."""

from collections.abc import Sequence

import torch

from xavatar.errors import XAvatarError


def check_tensor(
    value: object,
    name: str,
    shape: Sequence[int | None],
    *,
    error: type[XAvatarError] = XAvatarError,
    finite: bool = True,
) -> torch.Tensor:
    """Check that ``value`` is a float tensor of ``shape`` (``None`` = any size), all finite.

    Returns the tensor unchanged; raises ``error`` with a message naming ``name`` and the
    expected shape otherwise.
    """
    if not isinstance(value, torch.Tensor):
        raise error(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    if value.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, value.shape, strict=True)
    ):
        raise error(f"{name} must have shape {want}, got {tuple(value.shape)}")
    if not value.is_floating_point():
        raise error(f"{name} must be a floating-point tensor, got {value.dtype}")
    if finite and not bool(torch.isfinite(value).all()):
        bad = int((~torch.isfinite(value)).sum())
        raise error(f"{name} contains {bad} NaN/inf value(s)")
    return value


def check_device(name: str) -> torch.device:
    """``"cpu"`` or ``"cuda"`` as a device, with a one-line error for anything else or for a
    CUDA request on a machine without a GPU."""
    if name not in ("cpu", "cuda"):
        raise XAvatarError(f"unknown --device {name!r}; use cpu or cuda")
    if name == "cuda" and not torch.cuda.is_available():
        raise XAvatarError("--device cuda was asked for, but no CUDA GPU is available here")
    return torch.device(name)
