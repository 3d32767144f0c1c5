"""``xavatar animate``: drive a trained avatar with new body poses, gestures and expressions.

Per frame: marching cubes of the canonical occupancy conditioned on the frame's θ_b and ψ, then

* ``fast`` mode — forward-skin the canonical mesh with the learned weights (no root finding);
* ``exact`` mode — extract the mesh directly on a posed-space grid, every query root-found
  with the full init set (much slower, the field itself rather than a skinned mesh);

per-vertex colours from the texture field; ``NNNN_def.ply`` per frame, optional PNG renders
and an MP4.  Meshes are in the motion's world frame (its translation applied).  SMPLX+D runs
(:mod:`xavatar.train.displacements`) are posed directly: the displaced body mesh per frame.
"""

import logging
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from tqdm import tqdm

from xavatar.animate.meshing import extract_mesh, largest_component
from xavatar.body.base import BodyModel, BodyParams
from xavatar.data.params import read_amass_npz, read_params_pkl
from xavatar.data.xhumans import SMPLX_KEYS
from xavatar.errors import XAvatarError
from xavatar.io import prepare_output_dir
from xavatar.train.trainer import load_run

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


def _neural_frames(avatar, body, spec, params, resolution: int, mode: str):
    """Per-frame mesh function of a trained X-Avatar / SNARF run: i → (vertices, faces, rgb)."""
    from xavatar.train.trainer import method_condition

    dev = avatar.bbox_min.device
    with torch.no_grad():
        posed = body(params)
        cond_all = method_condition(spec.method, body, body.condition(params))

    def frame(i: int):
        cond = cond_all[i : i + 1].to(dev)
        tfs = posed.bone_transforms[i : i + 1].to(dev)
        if mode == "fast":

            def canonical(x):
                return avatar.canonical_occupancy(x[None].to(dev), cond)[0]

            lo, hi = avatar.bbox_min.cpu().numpy(), avatar.bbox_max.cpu().numpy()
            v, f, _ = extract_mesh(canonical, lo, hi, resolution)
            v, f = largest_component(v, f)
            xc = torch.from_numpy(v)[None].to(dev)
            with torch.no_grad():
                xd = avatar.deformer.forward_skinning(xc, tfs)[0].cpu().numpy()
        else:
            body_v = posed.vertices[i].numpy()
            lo, hi = body_v.min(0) - 0.15, body_v.max(0) + 0.15

            def deformed(x):
                return avatar.query(x[None].to(dev), cond, tfs)["logits"][0]

            v, f, _ = extract_mesh(deformed, lo, hi, resolution)
            v, f = largest_component(v, f)
            with torch.no_grad():
                q = avatar.query(torch.from_numpy(v)[None].to(dev), cond, tfs)
            xc, xd = q["xc"], v
        colors = np.full((len(v), 3), 200, np.uint8)
        if len(v):
            rgb = []
            for s in range(0, xc.shape[1], 50_000):
                _, c = avatar.normals_and_color(xc[:, s : s + 50_000], cond, tfs)
                rgb.append(c[0].detach().cpu().numpy())
            colors = (np.clip(np.concatenate(rgb), 0, 1) * 255).astype(np.uint8)
        return xd, f, colors

    return frame


def _displaced_frames(model, params):
    """Per-frame mesh function of an SMPLX+D run (the body mesh, displaced)."""
    faces = model.faces.numpy()
    colors = (np.clip(model.colors.numpy(), 0, 1) * 255).astype(np.uint8)

    def frame(i: int):
        with torch.no_grad():
            v = model(params[i : i + 1])[0].numpy()
        return v, faces, colors

    return frame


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
    """Animate any run (X-Avatar, SNARF or SMPLX+D); returns {"frames", "seconds_per_frame",
    "names", ...}.  ``resolution`` and ``mode`` do not apply to SMPLX+D (a fixed mesh)."""
    from xavatar.train.trainer import read_run_spec

    if mode not in ("fast", "exact"):
        raise XAvatarError(f"unknown --mode {mode!r}; use fast or exact")
    if resolution < 16:
        raise XAvatarError("--resolution must be ≥ 16")
    spec = read_run_spec(run)
    if spec.method == "smplx-d":
        from xavatar.train.displacements import load_displaced

        model = load_displaced(run, spec)
        names, params = load_motion(motion, model.body)
        frame_mesh = _displaced_frames(model, params)
    else:
        avatar, body, spec, _ = load_run(run, device)
        names, params = load_motion(motion, body)
        frame_mesh = _neural_frames(avatar, body, spec, params, resolution, mode)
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
            "method": spec.method, "spec": spec}  # fmt: skip
