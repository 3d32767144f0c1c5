"""Biovision Hierarchy (BVH) files: read any channel order, write ours.

A BVH joint's world transform is parent world · T(offset [+ position channels]) · R, with R the
product of its rotation channels in the order they are listed (intrinsic Euler angles in
degrees, e.g. ``Zrotation Xrotation Yrotation`` → R = Rz·Rx·Ry).  All channels zero is the rest
pose, whose bone frames are the world axes, so R is exactly a local rotation in the sense of
:mod:`xavatar.motion.kinematics`.  Position channels are honoured on the root (the root path);
on other joints they are ignored with a note in the report (rigid skeletons only).
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xavatar.errors import DataError
from xavatar.motion.kinematics import euler_to_matrix, matrix_to_euler

_ROT = {"xrotation": "X", "yrotation": "Y", "zrotation": "Z"}
_POS = {"xposition": 0, "yposition": 1, "zposition": 2}


@dataclass
class BVH:
    """A parsed BVH file (J joints without end sites, T frames).

    names (J,), parents (J,) (-1 root), offsets (J, 3) in file units, channels: per joint the
    channel names as written, frame_time in seconds, motion (T, C) all channel values, and
    ``end_sites`` {joint index: offset} (kept for writing, unused for transfer).
    """

    names: list[str]
    parents: list[int]
    offsets: np.ndarray
    channels: list[list[str]]
    frame_time: float
    motion: np.ndarray
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def num_frames(self) -> int:
        return self.motion.shape[0]

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions of the rest pose (all channels zero), file units."""
        pos = np.zeros((len(self.names), 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] + (pos[p] if p >= 0 else 0.0)
        return pos

    def local_rotations(self) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Local rotations (T, J, 3, 3), root joint positions (T, 3) and notes (ignored
        channels) from the motion data."""
        t, j = self.num_frames, len(self.names)
        rot = np.broadcast_to(np.eye(3), (t, j, 3, 3)).copy()
        root = np.broadcast_to(self.offsets[0], (t, 3)).copy()
        notes = []
        col = 0
        for k, chans in enumerate(self.channels):
            order = "".join(_ROT[c.lower()] for c in chans if c.lower() in _ROT)
            rot_cols = [col + i for i, c in enumerate(chans) if c.lower() in _ROT]
            if order:
                rot[:, k] = euler_to_matrix(order, self.motion[:, rot_cols])
            pos = [(col + i, _POS[c.lower()]) for i, c in enumerate(chans) if c.lower() in _POS]
            if pos and self.parents[k] < 0:
                for c, axis in pos:
                    root[:, axis] += self.motion[:, c]
            elif pos and np.abs(self.motion[:, [c for c, _ in pos]]).max() > 1e-9:
                notes.append(f"position channels of {self.names[k]} ignored")
            col += len(chans)
        return rot, root, notes


def _tokens(text: str) -> list[str]:
    return text.replace("{", " { ").replace("}", " } ").split()


def read_bvh(path: str | Path) -> BVH:
    """Parse a BVH file; one-line :class:`DataError` for anything malformed."""
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        raise DataError(f"missing file {path}") from None
    except OSError as exc:
        raise DataError(f"{path} is not readable ({exc.strerror or exc})") from exc
    head, sep, tail = text.partition("MOTION")
    if "HIERARCHY" not in head:
        raise DataError(f"{path} is not a BVH file (no HIERARCHY section)")
    if not sep:
        raise DataError(f"{path}: a BVH with no motion (no MOTION section)")
    tok = _tokens(head.split("HIERARCHY", 1)[1])
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []
    i = 0

    def need(count: int) -> list[str]:
        nonlocal i
        if i + count > len(tok):
            raise DataError(f"{path}: the HIERARCHY section ends early")
        out = tok[i : i + count]
        i += count
        return out

    def number(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise DataError(f"{path}: expected a number in the hierarchy, got {s!r}") from None
        if not np.isfinite(v):
            raise DataError(f"{path}: the hierarchy contains NaN/inf")
        return v

    pending_end = False
    while i < len(tok):
        word = tok[i]
        i += 1
        key = word.upper()
        if key in ("ROOT", "JOINT"):
            (name,) = need(1)
            if key == "ROOT" and stack:
                raise DataError(f"{path}: ROOT {name} inside another joint")
            if key == "ROOT" and names:
                raise DataError(f"{path}: more than one ROOT; xavatar reads one skeleton")
            if key == "JOINT" and not stack:
                raise DataError(f"{path}: JOINT {name} outside the ROOT")
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            if need(1) != ["{"]:
                raise DataError(f"{path}: expected '{{' after {key} {name}")
            stack.append(len(names) - 1)
        elif key == "END":
            need(1)  # "Site"
            if need(1) != ["{"]:
                raise DataError(f"{path}: expected '{{' after End Site")
            pending_end = True
        elif key == "OFFSET":
            values = [number(v) for v in need(3)]
            if pending_end:
                if stack:
                    end_sites[stack[-1]] = np.array(values)
            elif stack:
                offsets[stack[-1]] = values
        elif key == "CHANNELS":
            (n,) = need(1)
            if not n.isdigit():
                raise DataError(f"{path}: CHANNELS needs a count, got {n!r}")
            chans = need(int(n))
            bad = [c for c in chans if c.lower() not in _ROT and c.lower() not in _POS]
            if bad:
                raise DataError(f"{path}: unknown channel {bad[0]!r} of joint {names[-1]}")
            if pending_end or not stack:
                raise DataError(f"{path}: CHANNELS outside a joint")
            channels[stack[-1]] = chans
        elif word == "}":
            if pending_end:
                pending_end = False
            elif stack:
                stack.pop()
            else:
                raise DataError(f"{path}: unbalanced '}}' in the hierarchy")
        else:
            raise DataError(f"{path}: unexpected {word!r} in the hierarchy")
    if not names:
        raise DataError(f"{path}: the hierarchy has no joints")
    if stack:
        raise DataError(f"{path}: the hierarchy is not closed (missing '}}')")
    lines = tail.strip().splitlines()
    frames, frame_time, row = None, None, 0
    while row < len(lines) and (frames is None or frame_time is None):
        line = lines[row].strip()
        row += 1
        low = line.lower()
        try:
            if low.startswith("frames:"):
                frames = int(line.split(":", 1)[1])
            elif low.startswith("frame time:"):
                frame_time = float(line.split(":", 1)[1])
        except ValueError:
            raise DataError(f"{path}: unreadable {line!r}") from None
    if frames is None or frame_time is None:
        raise DataError(f"{path}: the MOTION section needs 'Frames:' and 'Frame Time:'")
    if frames <= 0:
        raise DataError(f"{path}: a BVH with no motion (Frames: {frames})")
    if not np.isfinite(frame_time) or frame_time <= 0:
        raise DataError(f"{path}: Frame Time must be a positive number of seconds")
    n_chan = sum(len(c) for c in channels)
    try:
        data = np.array(" ".join(lines[row:]).split(), dtype=np.float64)
    except ValueError:
        raise DataError(f"{path}: the motion data holds something that is not a number") from None
    if n_chan == 0:
        raise DataError(f"{path}: no joint has CHANNELS, so the file holds no motion")
    if data.size < frames * n_chan:
        got = data.size // n_chan
        raise DataError(
            f"{path}: 'Frames: {frames}' but only {got} complete frames of {n_chan} channels"
        )
    if data.size > frames * n_chan and data.size % n_chan == 0:
        raise DataError(
            f"{path}: 'Frames: {frames}' but the data holds {data.size // n_chan} frames"
        )
    if data.size != frames * n_chan:
        raise DataError(
            f"{path}: {data.size} motion values are not {frames} frames × {n_chan} channels"
        )
    motion = data.reshape(frames, n_chan)
    if not np.isfinite(motion).all():
        r, c = np.argwhere(~np.isfinite(motion))[0]
        raise DataError(f"{path}: the motion contains NaN/inf (frame {r}, channel {c})")
    return BVH(names, parents, np.array(offsets, np.float64), channels, frame_time, motion,
               end_sites)  # fmt: skip


def write_bvh(
    path: str | Path,
    names: list[str],
    parents: list[int],
    rest: np.ndarray,
    rotations: np.ndarray,
    root: np.ndarray,
    fps: float,
    order: str = "ZXY",
    scale: float = 100.0,
) -> None:
    """Write a skeleton motion as BVH.

    rest (J, 3) rest joint positions (m), rotations (T, J, 3, 3) local rotations, root (T, 3)
    root joint positions (m); ``scale`` 100 writes centimetres (what Blender, MotionBuilder and
    game engines expect of a human), ``order`` the Euler order of every joint's channels.
    Leaf joints get an End Site 5 cm along their parent bone.
    """
    children: dict[int, list[int]] = {j: [] for j in range(len(names))}
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
    rot_names = [f"{a}rotation" for a in order]
    out: list[str] = ["HIERARCHY"]

    def fmt(v) -> str:
        return " ".join(f"{x:.6f}" for x in v)

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        p = parents[j]
        offset = rest[j] * scale if p < 0 else (rest[j] - rest[p]) * scale
        out.append(f"{pad}{'ROOT' if p < 0 else 'JOINT'} {names[j]}")
        out.append(pad + "{")
        out.append(f"{pad}\tOFFSET {fmt(offset)}")
        chans = (["Xposition", "Yposition", "Zposition"] if p < 0 else []) + rot_names
        out.append(f"{pad}\tCHANNELS {len(chans)} {' '.join(chans)}")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            d = rest[j] - rest[p] if p >= 0 else np.array([0.0, 1.0, 0.0])
            d = d / (np.linalg.norm(d) + 1e-12) * 0.05 * scale
            out.append(f"{pad}\tEnd Site")
            out.append(f"{pad}\t{{\n{pad}\t\tOFFSET {fmt(d)}\n{pad}\t}}")
        out.append(pad + "}")

    roots = [j for j, p in enumerate(parents) if p < 0]
    if len(roots) != 1:
        raise DataError("a BVH needs exactly one root joint")
    emit(roots[0], 0)
    order_of = []

    def visit(j: int) -> None:
        order_of.append(j)
        for c in children[j]:
            visit(c)

    visit(roots[0])
    euler = matrix_to_euler(order, rotations[:, order_of])  # (T, J, 3) degrees
    position = (root - rest[roots[0]]) * scale
    t = rotations.shape[0]
    out += ["MOTION", f"Frames: {t}", f"Frame Time: {1.0 / fps:.10f}"]
    for f in range(t):
        values = np.concatenate([position[f], euler[f].reshape(-1)])
        out.append(" ".join(f"{x:.6f}" for x in values))
    Path(path).write_text("\n".join(out) + "\n")
