"""Safe output handling: outputs go only where the user said, nothing is overwritten silently."""

import os
from collections.abc import Iterable
from pathlib import Path

from xavatar.errors import XAvatarError


def prepare_output_dir(out_dir: str | Path, files: Iterable[str], force: bool = False) -> Path:
    """Create ``out_dir`` if needed and refuse to overwrite any of ``files`` without ``force``.

    Only the named files are ever replaced; anything else in the folder is left alone.
    """
    out = Path(out_dir)
    if any(p.exists() and not p.is_dir() for p in (out, *out.parents)):
        raise XAvatarError(f"--out {out}: a part of this path exists and is not a folder")
    if out.exists() and not out.is_dir():
        raise XAvatarError(f"--out {out} exists and is not a folder")
    existing = [name for name in files if (out / name).exists()]
    if existing and not force:
        raise XAvatarError(
            f"{out} already holds {', '.join(existing)}; pass --force to overwrite them"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise XAvatarError(f"cannot create --out {out}: {exc.strerror or exc}") from exc
    return out


def cache_dir() -> Path:
    """Where xavatar caches derived model data: ``$XAVATAR_CACHE_DIR`` or ``~/.cache/xavatar``."""
    return Path(os.environ.get("XAVATAR_CACHE_DIR", Path.home() / ".cache" / "xavatar"))


def require_empty_dir(out: Path, force: bool, hint: str) -> None:
    """Refuse an ``out`` that is a file, or a non-empty folder unless ``force``."""
    if out.exists() and not out.is_dir():
        raise XAvatarError(f"--out {out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not force:
        raise XAvatarError(f"{out} is not empty; {hint}")
