"""Safe output handling: outputs go only where the user said, nothing is overwritten silently."""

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
