"""``xavatar animate``: drive any fitted method with new body poses, gestures and expressions.

The run folder's method (:mod:`xavatar.methods`) turns each frame's parameters into a mesh —
for neural avatars marching cubes + skinning in ``fast`` or ``exact`` mode
(:mod:`xavatar.model.extract`), for SMPLX+D the displaced body.  Writes ``NNNN_def.ply`` per
frame (vertex colours), optional PNG renders and an MP4.  Meshes are in the motion's world
frame (its translation applied).
"""

import logging
import time
from pathlib import Path

import numpy as np
import trimesh

from xavatar.body.base import BodyModel, BodyParams
from xavatar.data.params import read_amass_npz, read_params_pkl
from xavatar.data.xhumans import SMPLX_KEYS
from xavatar.errors import XAvatarError
from xavatar.io import prepare_output_dir
from xavatar.methods import load_run
from xavatar.progress import Progress
from xavatar.validate import check_device

log = logging.getLogger(__name__)
#: The video ``animate --video`` writes into OUT.
VIDEO_FILE = "animation.mp4"


def load_motion(path: str | Path, body: BodyModel) -> tuple[list[str], BodyParams]:
    """Frame names and parameters from a motion file (``.bvh``, AMASS/GRAB or xavatar
    ``.npz``, joint-position ``.npz``, ARKit ``.csv``: imported on the fly for ``body``'s shape
    through :mod:`xavatar.motion`, at its default 30 fps), a take folder (with ``SMPLX/`` or
    ``ANNY/``), or a folder of parameter ``.pkl`` files."""
    from xavatar.data.params import anny_sizes, check_param_magnitudes, params_from_dicts
    from xavatar.motion import MOTION_SUFFIXES

    path = Path(path)
    if not path.exists():
        raise XAvatarError(f"motion {path} does not exist")
    if path.is_file() and path.suffix.lower() in MOTION_SUFFIXES:
        if path.suffix.lower() == ".npz" and body.name == "smplx" and _is_split_amass(path):
            p = read_amass_npz(path, body)  # the user's own SMPL-X motion: exact, no resampling
        else:
            from xavatar.motion.importer import DEFAULT_FPS, motion_params

            p, _ = motion_params(path, body, fps=DEFAULT_FPS)
        return [f"{i:04d}" for i in range(p.batch_size)], p
    folder = path
    for sub in ("SMPLX", "ANNY"):
        if (path / sub).is_dir():
            folder = path / sub
    files = sorted(folder.glob("*.pkl"))
    if not files:
        raise XAvatarError(f"{path}: no motion files (.npz, SMPLX/*.pkl or ANNY/*.pkl)")
    sizes = SMPLX_KEYS if body.name == "smplx" else anny_sizes(body)
    params = params_from_dicts([read_params_pkl(f, sizes) for f in files], body)
    return [f.stem for f in files], check_param_magnitudes(params, body, files)


def _is_split_amass(path: Path) -> bool:
    """An AMASS/GRAB npz with the split keys (root_orient, pose_body, pose_hand)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return {"root_orient", "pose_body", "pose_hand", "trans"} <= set(f.files)
    except Exception:
        return False  # the motion reader reports what is wrong with the file


def front_camera(mesh_bounds: np.ndarray, width: int = 512, height: int = 768):
    from xavatar.render.camera import Camera, look_at

    center = mesh_bounds.mean(0)
    size = (mesh_bounds[1] - mesh_bounds[0]).max()
    f = height * 1.1
    k = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    eye = center + np.array([0.0, 0.0, 1.3 * size + 0.5])
    return Camera(k, look_at(eye, center), width, height)


def output_files(frames: int, render: bool, video: bool) -> list[str]:
    """The files ``animate`` writes into OUT for ``frames`` frames (all refused without --force
    when they already exist)."""
    names = [f"{k:04d}_def.ply" for k in range(frames)]
    if render:
        names += [f"{k:04d}.png" for k in range(frames)]
    if video:
        names.append(VIDEO_FILE)
    return names


def write_video(path: Path, frames: list[np.ndarray], fps: int = 15) -> None:
    """Frames (H, W, 3) uint8 → an H.264 MP4 through the ffmpeg that ``imageio-ffmpeg`` ships;
    written to a temporary file beside ``path`` and renamed, so no half video is left."""
    import os

    try:
        import imageio_ffmpeg
    except ImportError as exc:
        raise XAvatarError(
            "--video needs the imageio-ffmpeg package (pip install imageio-ffmpeg)"
        ) from exc
    h, w = frames[0].shape[:2]
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        writer = imageio_ffmpeg.write_frames(str(tmp), (w, h), fps=fps, codec="libx264",
                                             macro_block_size=2, quality=7)  # fmt: skip
        try:
            writer.send(None)  # start ffmpeg
            for img in frames:
                writer.send(np.ascontiguousarray(img[..., :3], dtype=np.uint8))
        finally:
            writer.close()
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:
        tmp.unlink(missing_ok=True)
        raise XAvatarError(
            f"could not write {path} ({exc}); the meshes are in {path.parent}"
        ) from exc


def animate(
    run: str | Path,
    motion: str | Path,
    out: str | Path,
    resolution: int = 256,
    mode: str = "track",
    render: bool = False,
    video: bool = False,
    every: int = 1,
    device: str = "cpu",
    force: bool = False,
) -> dict:
    """Animate a run of any registered method; returns {"frames", "seconds_per_frame" (the
    mean), "frame_seconds" (each frame's mesh + colours + PLY), "names", "method", ...}.
    ``resolution`` and ``mode`` apply to implicit surfaces only.

    Writes OUT/NNNN_def.ply per frame, with ``render`` OUT/NNNN.png and with ``video``
    OUT/animation.mp4; none of them replaces an existing file without ``force``."""
    if mode not in ("track", "fast", "exact"):
        raise XAvatarError(f"unknown --mode {mode!r}; use track, fast or exact")
    if resolution < 16:
        raise XAvatarError("--resolution must be ≥ 16")
    if every < 1:
        raise XAvatarError(f"--every must be ≥ 1 (use every n-th frame), got {every}")
    check_device(device)
    model, record = load_run(run, device)
    names, params = load_motion(motion, model.body)
    picks = list(range(0, params.batch_size, every))
    out = prepare_output_dir(out, output_files(len(picks), render, video), force=force)
    frame_mesh = model.posed_meshes(params, resolution, mode)
    times, frames_png = [], []
    for k, i in enumerate(Progress(picks, "animate", unit="frame")):
        t0 = time.perf_counter()
        v, f, colors = frame_mesh(i)
        mesh = trimesh.Trimesh(v, f, vertex_colors=colors, process=False)
        mesh.export(out / f"{k:04d}_def.ply")
        times.append(time.perf_counter() - t0)
        if render or video:
            from xavatar.render.raycast import render_mesh

            img = render_mesh(mesh, front_camera(mesh.bounds), shading="lambert",
                              background=(255, 255, 255)).color  # fmt: skip
            if render:
                import imageio.v3 as iio

                iio.imwrite(out / f"{k:04d}.png", img)
            frames_png.append(img)
    if video and frames_png:
        write_video(out / VIDEO_FILE, frames_png)
    return {"frames": len(picks), "seconds_per_frame": float(np.mean(times)) if times else 0.0,
            "frame_seconds": [float(t) for t in times],
            "names": [names[i] for i in picks], "mode": mode, "resolution": resolution,
            "method": record.method, "record": record}  # fmt: skip
