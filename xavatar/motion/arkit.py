"""ARKit blend-shape curves (Live Link Face CSV) → the body model's expression ψ.

A Live Link Face CSV has one row per frame: ``Timecode`` (hh:mm:ss:ff.fff), ``BlendShapeCount``,
the 52 ARKit coefficients by name (``EyeBlinkLeft``, …, ``TongueOut``; ARKit's
``ARFaceAnchor.BlendShapeLocation`` names with a capital first letter) and head / eye
rotations (ignored here).  Anny's 52 facial actions are the same ARKit set (``browDownLeft`` …
``tongueOut``), so the curves map one to one by name, whatever the column order; names are
matched without regard to case.
"""

import csv
from pathlib import Path

import numpy as np

from xavatar.errors import DataError
from xavatar.motion.kinematics import resample_linear

#: Frame rate assumed for the ``ff`` part of a timecode when the file has no usable timing.
DEFAULT_TIMECODE_FPS = 60.0


def _seconds(code: str) -> float | None:
    """``hh:mm:ss:ff.fff`` → seconds, with ff at :data:`DEFAULT_TIMECODE_FPS` (None if not a
    timecode)."""
    parts = code.strip().split(":")
    if len(parts) != 4:
        return None
    try:
        h, m, s = (int(p) for p in parts[:3])
        f = float(parts[3])
    except ValueError:
        return None
    return h * 3600 + m * 60 + s + f / DEFAULT_TIMECODE_FPS


def read_arkit_csv(
    path: str | Path, labels: list[str], fps: float | None = None
) -> tuple[np.ndarray, float, list[str]]:
    """Curves of ``labels`` (the body model's ARKit expression names) → (T, len(labels)),
    the frame rate, and the labels the file lacked (left at 0).

    ``fps``: resample to this rate (from the timecodes); None keeps the file's rows.
    Raises a one-line :class:`DataError` for a file without ARKit columns, NaN or a ragged row.
    """
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise DataError(f"missing file {path}") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DataError(f"{path} is not a readable CSV ({exc})") from exc
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise DataError(f"{path}: empty CSV")
    header = [h.strip() for h in rows[0]]
    column = {h.lower(): i for i, h in enumerate(header)}
    found = {lab: column[lab.lower()] for lab in labels if lab.lower() in column}
    if not found:
        raise DataError(
            f"{path}: no ARKit blend-shape columns (expected names like EyeBlinkLeft, JawOpen; "
            f"the header has {', '.join(header[:6])}{' …' if len(header) > 6 else ''})"
        )
    data = rows[1:]
    if not data:
        raise DataError(f"{path}: the CSV has a header but no frames")
    values = np.zeros((len(data), len(labels)))
    for r, row in enumerate(data):
        if len(row) != len(header):
            raise DataError(f"{path}: row {r + 2} has {len(row)} fields, the header {len(header)}")
        for k, lab in enumerate(labels):
            if lab in found:
                try:
                    values[r, k] = float(row[found[lab]])
                except ValueError:
                    raise DataError(
                        f"{path}: row {r + 2}, {header[found[lab]]}: {row[found[lab]]!r} is "
                        "not a number"
                    ) from None
    if not np.isfinite(values).all():
        r, k = np.argwhere(~np.isfinite(values))[0]
        raise DataError(f"{path}: NaN/inf in {header[found[labels[k]]]} (row {r + 2})")
    times = None
    if "timecode" in column:
        t = [_seconds(row[column["timecode"]]) for row in data]
        if all(x is not None for x in t) and len(t) > 1 and np.all(np.diff(t) > 0):
            times = np.asarray(t) - t[0]
    file_fps = (len(times) - 1) / times[-1] if times is not None else DEFAULT_TIMECODE_FPS
    if fps is not None and len(data) > 1:
        base = times if times is not None else np.arange(len(data)) / file_fps
        target = np.arange(int(np.floor(base[-1] * fps + 1e-6)) + 1) / fps
        at = np.interp(target, base, np.arange(len(data)))
        values = resample_linear(values, at)
        file_fps = fps
    missing = [lab for lab in labels if lab not in found]
    return values.astype(np.float32), float(file_fps), missing


def write_arkit_csv(path: str | Path, labels: list[str], values: np.ndarray, fps: float) -> None:
    """Write curves in the Live Link Face layout (used by tests and for round trips)."""
    names = [lab[0].upper() + lab[1:] for lab in labels]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["Timecode", "BlendShapeCount", *names])
        for i, row in enumerate(values):
            sec = i / fps
            frames = (sec % 1) * DEFAULT_TIMECODE_FPS
            code = f"{int(sec // 3600):02d}:{int(sec // 60) % 60:02d}:{int(sec) % 60:02d}:"
            w.writerow([f"{code}{frames:06.3f}", len(labels), *(f"{v:.6f}" for v in row)])
