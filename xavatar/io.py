"""Safe output handling: outputs go only where the user said, nothing is overwritten silently."""

import os
import uuid
from collections.abc import Iterable
from pathlib import Path

from xavatar.errors import XAvatarError


def prepare_output_dir(out_dir: str | Path, files: Iterable[str], force: bool = False) -> Path:
    """Create ``out_dir`` if needed (proving it writable) and refuse to overwrite any of
    ``files`` without ``force``.

    Only the named files are ever replaced; anything else in the folder is left alone.
    """
    out = Path(out_dir)
    if any(p.exists() and not p.is_dir() for p in (out, *out.parents)):
        raise XAvatarError(f"--out {out}: a part of this path exists and is not a folder")
    if out.exists() and not out.is_dir():
        raise XAvatarError(f"--out {out} exists and is not a folder")
    existing = [name for name in files if (out / name).exists()]
    if existing and not force:
        shown = ", ".join(existing[:5]) + (f" and {len(existing) - 5} more" * (len(existing) > 5))
        raise XAvatarError(f"{out} already holds {shown}; pass --force to overwrite them")
    return check_writable_dir(out, "--out")


def check_writable_dir(
    folder: str | Path, option: str = "--out", target: str | Path | None = None
) -> Path:
    """Create ``folder`` if needed and prove that files can be written there, before any work.

    A probe file is written and removed again; anything already in the folder is left alone.
    Raises a one-line :class:`XAvatarError` naming ``option`` (with ``target``, the file the
    option names, when that is not the folder itself) and the reason otherwise.
    """
    folder = Path(folder)
    name = f"{option} {folder if target is None else target}"
    if any(p.exists() and not p.is_dir() for p in (folder, *folder.parents)):
        raise XAvatarError(f"{name}: a part of this path exists and is not a folder")
    probe = folder / f".xavatar-write-probe-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe.touch(exist_ok=False)
        probe.unlink()
    except OSError as exc:
        where = "" if target is None else f" (folder {folder})"
        raise XAvatarError(f"{name} is not writable{where}: {exc.strerror or exc}") from exc
    return folder


def cache_dir() -> Path:
    """Where xavatar caches derived model data: ``$XAVATAR_CACHE_DIR`` or ``~/.cache/xavatar``."""
    return Path(os.environ.get("XAVATAR_CACHE_DIR", Path.home() / ".cache" / "xavatar"))


def require_empty_dir(out: Path, force: bool, hint: str) -> None:
    """Refuse an ``out`` that is a file, or a non-empty folder unless ``force``."""
    if out.exists() and not out.is_dir():
        raise XAvatarError(f"--out {out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not force:
        raise XAvatarError(f"{out} is not empty; {hint}")
