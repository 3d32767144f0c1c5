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
from tqdm import tqdm

from xavatar.body.base import BodyModel, BodyParams
from xavatar.data.params import read_amass_npz, read_params_pkl
from xavatar.data.xhumans import SMPLX_KEYS
from xavatar.errors import XAvatarError
from xavatar.io import prepare_output_dir
from xavatar.methods import load_run

log = logging.getLogger(__name__)


def load_motion(path: str | Path, body: BodyModel) -> tuple[list[str], BodyParams]:
    """Frame names and parameters from an AMASS/GRAB ``.npz``, a take folder (with ``SMPLX/``
    or ``ANNY/``), or a folder of parameter ``.pkl`` files."""
    from xavatar.data.params import anny_sizes, params_from_dicts

    path = Path(path)
    if not path.exists():
        raise XAvatarError(f"motion {path} does not exist")
    if path.is_file() and path.suffix == ".npz":
        p = read_amass_npz(path, body)
        return [f"{i:04d}" for i in range(p.batch_size)], p
    folder = path
    for sub in ("SMPLX", "ANNY"):
        if (path / sub).is_dir():
            folder = path / sub
    files = sorted(folder.glob("*.pkl"))
    if not files:
        raise XAvatarError(f"{path}: no motion files (.npz, SMPLX/*.pkl or ANNY/*.pkl)")
    sizes = SMPLX_KEYS if body.name == "smplx" else anny_sizes(body)
    return [f.stem for f in files], params_from_dicts(
        [read_params_pkl(f, sizes) for f in files], body
    )


def front_camera(mesh_bounds: np.ndarray, width: int = 512, height: int = 768):
    from xavatar.render.camera import Camera, look_at

    center = mesh_bounds.mean(0)
    size = (mesh_bounds[1] - mesh_bounds[0]).max()
    f = height * 1.1
    k = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    eye = center + np.array([0.0, 0.0, 1.3 * size + 0.5])
    return Camera(k, look_at(eye, center), width, height)


def animate(
    run: str | Path,
    motion: str | Path,
    out: str | Path,
    resolution: int = 256,
    mode: str = "fast",
    render: bool = False,
    video: bool = False,
    every: int = 1,
    device: str = "cpu",
    force: bool = False,
) -> dict:
    """Animate a run of any registered method; returns {"frames", "seconds_per_frame",
    "names", "method", ...}.  ``resolution`` and ``mode`` apply to implicit surfaces only."""
    if mode not in ("fast", "exact"):
        raise XAvatarError(f"unknown --mode {mode!r}; use fast or exact")
    if resolution < 16:
        raise XAvatarError("--resolution must be ≥ 16")
    model, record = load_run(run, device)
    names, params = load_motion(motion, model.body)
    frame_mesh = model.posed_meshes(params, resolution, mode)
    picks = list(range(0, params.batch_size, max(every, 1)))
    out = prepare_output_dir(out, [f"{i:04d}_def.ply" for i in range(len(picks))], force=force)
    times, frames_png = [], []
    for k, i in enumerate(tqdm(picks, desc="animate", unit="frame", disable=None)):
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
        import imageio.v3 as iio

        try:
            iio.imwrite(out / "animation.mp4", np.stack(frames_png), fps=15, codec="libx264")
        except Exception as exc:  # no ffmpeg backend: keep the frames, say why
            raise XAvatarError(
                f"could not write animation.mp4 ({exc}); the PNG frames are in {out}"
            ) from exc
    return {"frames": len(picks), "seconds_per_frame": float(np.mean(times)) if times else 0.0,
            "names": [names[i] for i in picks], "mode": mode, "resolution": resolution,
            "method": record.method, "record": record}  # fmt: skip
