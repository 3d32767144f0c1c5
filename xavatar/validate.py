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
    low: float | None = None,
    high: float | None = None,
    hint: str = "",
) -> torch.Tensor:
    """Check that ``value`` is a float tensor of ``shape`` (``None`` = any size), all finite,
    and (when given) every value within ``[low, high]``.

    Returns the tensor unchanged; raises ``error`` with a message naming ``name`` and the
    expected shape or range (followed by ``hint``) otherwise.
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
    if low is not None or high is not None:
        _check_range(value, name, low, high, error, hint)
    return value


def _where(value: torch.Tensor, flat_index: int) -> str:
    """Where a flat index of a (B, ...) tensor lies: " (frame b, index j)", frame only if B > 1."""
    per_frame = max(value[0].numel(), 1) if value.ndim > 1 else 1
    b, j = divmod(flat_index, per_frame)
    frame = f"frame {b}, " if value.ndim > 1 and value.shape[0] > 1 else ""
    return f" ({frame}index {j})" if value.ndim > 1 else f" (index {b})"


def _check_range(value, name, low, high, error, hint) -> None:
    lo = -float("inf") if low is None else low
    hi = float("inf") if high is None else high
    outside = (value < lo) | (value > hi)
    if bool(outside.any()):
        flat = value.detach().reshape(-1)
        i = int(outside.reshape(-1).nonzero()[0])
        raise error(
            f"{name} has {float(flat[i]):.4g}{_where(value, i)}, outside the allowed range "
            f"[{lo:g}, {hi:g}]{hint}"
        )


def check_axis_angles(
    value: torch.Tensor,
    name: str,
    max_angle: float,
    *,
    error: type[XAvatarError] = XAvatarError,
) -> torch.Tensor:
    """Check that every axis-angle rotation in ``value`` (B, 3·K) turns by at most
    ``max_angle`` radians; raises ``error`` naming ``name``, the joint and the limit."""
    angles = value.detach().reshape(value.shape[0], -1, 3).norm(dim=-1)
    too_far = angles > max_angle
    if bool(too_far.any()):
        b, k = (int(x) for x in too_far.nonzero()[0])
        parts = [f"frame {b}"] * (value.shape[0] > 1) + [f"joint {k}"] * (angles.shape[1] > 1)
        where = f" ({', '.join(parts)})" if parts else ""
        raise error(
            f"{name} rotates by {float(angles[b, k]):.4g} rad{where}; at most "
            f"{max_angle:.4g} rad per joint is allowed (axis-angle in radians)"
        )
    return value


def check_device(name: str) -> torch.device:
    """``"cpu"`` or ``"cuda"`` as a device, with a one-line error for anything else or for a
    CUDA request on a machine without a GPU."""
    if name not in ("cpu", "cuda"):
        raise XAvatarError(f"unknown --device {name!r}; use cpu or cuda")
    if name == "cuda" and not torch.cuda.is_available():
        raise XAvatarError("--device cuda was asked for, but no CUDA GPU is available here")
    return torch.device(name)
