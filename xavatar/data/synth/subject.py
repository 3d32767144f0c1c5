"""``xavatar synth``: a complete synthetic subject in the X-Humans layout, with ground truth.

The subject is the open Anny body (any phenotype) wearing a loose striped shirt, trousers,
shoes and a hair volume (``garments.py``) with a painted UV texture (``texture.py``), performing
train and test takes whose body motions, hand gestures and facial expressions are disjoint
(``motions.py``).  Per frame it writes the watertight scan (``meshes_pkl``), the texture atlas,
the Anny registration (``ANNY/``), and with ``rgbd`` a colour + depth render and cameras (one
view per frame, going once around the person over each take: :func:`_render_setup`);
``depth_noise_mm`` corrupts only the written depth images (:func:`depth_sensor_noise`).
``minimal=True`` gives a minimally-clothed subject (the body surface itself, like GRAB);
``skirt=True`` adds a loose skirt joined by a boolean union (``skirt.py``), so the scans are no
longer body vertices plus offsets (and no ``scan_to_body.npy`` is written).
``pose_noise_deg`` / ``expression_noise`` write noisy registrations (``noise.py``): ``ANNY/``
holds the perturbed parameters and meshes, ``true_params/`` (same file names and format) the
true ones the scans were posed with; the scans are byte-identical to the noise-free subject's.
"""

import json
import logging
import re
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import trimesh

from xavatar.body.anny_backend import AnnyBody
from xavatar.data.params import params_to_dicts
from xavatar.data.synth.config import SynthConfig
from xavatar.data.synth.garments import clothing_displacement, garment_masks
from xavatar.data.synth.motions import TEST_PROGRAM, TRAIN_PROGRAM, Rig, poses_to_params, take_poses
from xavatar.data.synth.noise import perturb_registration
from xavatar.data.synth.skirt import (
    SkirtRig,
    is_closed,
    paint_skirt,
    separate_coincident,
    skirt_mesh,
    union_with_skirt,
)
from xavatar.data.synth.texture import paint_atlas, subject_texcoords
from xavatar.data.xhumans import (
    SUBJECT_FORMAT,
    SUBJECT_FORMAT_VERSION,
    ScanMesh,
    write_atlas_pkl,
    write_depth,
    write_params_pkl,
    write_scan_pkl,
)
from xavatar.errors import XAvatarError
from xavatar.io import check_writable_dir, require_empty_dir
from xavatar.progress import Progress

log = logging.getLogger(__name__)
#: Files synth writes at the top of a subject folder (replaced with --force).
OWN_FILES = ("gender.txt", "body_model.json", "scan_to_body.npy", "synth.json")
#: What a take folder written by synth holds (``meshes_ply``/``pcl``: in-dataset caches).
TAKE_ENTRIES = frozenset({"meshes_pkl", "ANNY", "true_params", "render", "meshes_ply", "pcl"})
#: Where a take of a subject with noisy registrations keeps the true parameters (and meshes).
TRUE_PARAMS_DIR = "true_params"
_TAKE_RE = re.compile(r"^Take\d+$")


def _check(cfg: SynthConfig) -> None:
    if not 1 <= cfg.train_takes <= len(TRAIN_PROGRAM):
        raise XAvatarError(f"--train-takes must be 1..{len(TRAIN_PROGRAM)}")
    if not 1 <= cfg.test_takes <= len(TEST_PROGRAM):
        raise XAvatarError(f"--test-takes must be 1..{len(TEST_PROGRAM)}")
    if cfg.frames < 2 or cfg.test_frames < 2:
        raise XAvatarError("--frames and --test-frames must be at least 2")
    if not 16 <= cfg.atlas_size <= 4096:
        raise XAvatarError("--atlas-size must be in 16..4096")
    if not 0.05 <= cfg.image_scale <= 2:
        raise XAvatarError("--image-scale must be in 0.05..2")
    if cfg.noise_mm < 0 or cfg.holes < 0:
        raise XAvatarError("--noise-mm and --holes must be ≥ 0")
    if cfg.depth_noise_mm < 0:
        raise XAvatarError("--depth-noise-mm must be ≥ 0")
    if cfg.depth_noise_mm > 0 and not cfg.rgbd:
        raise XAvatarError("--depth-noise-mm adds noise to the depth renders: it needs --rgbd")
    if not 0 <= cfg.pose_noise_deg <= 45 or not 0 <= cfg.expression_noise <= 1:
        raise XAvatarError("--pose-noise-deg must be in 0..45 and --expression-noise in 0..1")
    if len(cfg.phenotype) != 6 or not all(0 <= x <= 1 for x in cfg.phenotype):
        raise XAvatarError("--phenotype needs 6 values in [0, 1]")


class ScanBuilder:
    """Turns posed bodies into textured scans (shared state: topology, masks, atlas, UV split)."""

    def __init__(self, body: AnnyBody, cfg: SynthConfig) -> None:
        self.body, self.cfg = body, cfg
        faces = body.faces.numpy()
        comps = trimesh.graph.connected_components(
            trimesh.Trimesh(body.canonical_vertices.numpy(), faces, process=False).edges,
            nodes=np.arange(body.num_vertices),
        )
        # components: body, tongue (226 vertices), two eyeballs (72 each).  The tongue goes:
        # it floats in the mouth cavity as a closed solid of its own, which no scanner would
        # capture and which the occupancy labels would read as a second body.
        sizes = sorted(len(c) for c in comps)
        if sizes[:3] != [72, 72, 226] or len(sizes) != 4:
            raise XAvatarError(f"unexpected Anny topology: components of {sizes} vertices "
                               "(body, tongue 226, eyeballs 72 and 72 expected)")  # fmt: skip
        tongue = next(c for c in comps if len(c) == 226)
        keep_face = ~np.isin(faces, tongue).any(1)
        self.faces = faces[keep_face]
        tc, all_ftc = subject_texcoords(body)
        ftc = all_ftc[keep_face]
        # One scan vertex per (body vertex, uv) pair: UV seams split vertices as in real scans.
        pairs = np.stack([self.faces.reshape(-1), ftc.reshape(-1)], 1)
        uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)
        self.scan_to_body = uniq[:, 0]
        self.scan_uvs = tc[uniq[:, 1]]
        self.scan_faces = inverse.reshape(-1, 3)
        self.masks = garment_masks(body)
        cano = body.canonical_vertices.numpy()
        joints = {n: body.canonical_joints[i].numpy() for i, n in enumerate(body.bone_names)}
        labels = body.part_labels.numpy()
        eye_y = joints["eye.L"][1]
        mouth = cano[(labels == 4) & (cano[:, 1] < eye_y - 0.03)]  # mouth cavity (eyes_mouth)
        joints["mouth"] = np.array([0.0, mouth[:, 1].mean(), mouth[:, 2].max()])
        self.canonical = cano
        self.atlas = paint_atlas(
            cano, faces, tc, all_ftc, self.masks,
            body.part_labels.numpy(), joints, cfg.atlas_size, cfg.seed,
        )  # fmt: skip
        rng = np.random.default_rng(cfg.seed + 1)
        self.style = {
            "shirt": 0.025 * rng.uniform(0.85, 1.15), "pants": 0.013 * rng.uniform(0.85, 1.15),
            "hair": 0.045 * rng.uniform(0.8, 1.1), "shoes": 0.008,
            "fold_wavelength": 0.07 * rng.uniform(0.8, 1.2), "fold_phase": rng.uniform(0, 6.28),
        }  # fmt: skip
        names = body.bone_names
        self._angle_bones = {
            "elbow.L": "lowerarm01.L", "elbow.R": "lowerarm01.R", "knee.L": "lowerleg01.L",
            "knee.R": "lowerleg01.R", "hip.L": "upperleg01.L", "hip.R": "upperleg01.R",
            "shoulder.L": "upperarm01.L", "shoulder.R": "upperarm01.R",
        }  # fmt: skip
        self._angle_idx = {k: names.index(b) for k, b in self._angle_bones.items()}
        if cfg.skirt:
            self.skirt_rig = SkirtRig(body)
            paint_skirt(self.atlas, cfg.seed)
        hem = self.masks.shirt * np.clip((joints["spine03"][1] - cano[:, 1]) / 0.25, 0, 1)
        self.hem = hem.astype(np.float32)

    def scan(
        self,
        vertices: np.ndarray,
        local_rotations: np.ndarray,
        rng,
        joints: np.ndarray | None = None,
    ) -> ScanMesh:
        """vertices (V, 3) posed body, local_rotations (J, 3), joints (J, 3) posed joints (needed
        with ``skirt``) → the scan of that frame."""
        mesh = trimesh.Trimesh(vertices, self.faces, process=False)
        normals = np.asarray(mesh.vertex_normals, np.float32)
        v = vertices.astype(np.float32).copy()
        if not self.cfg.minimal:
            angles = {
                k: float(np.linalg.norm(local_rotations[i])) for k, i in self._angle_idx.items()
            }
            d = clothing_displacement(self.masks, self.canonical, angles, self.style)
            v += normals * d[:, None]
            raise_ = max(angles["shoulder.L"], angles["shoulder.R"]) / 1.3
            v[:, 1] += 0.03 * min(raise_, 1.2) * self.hem  # the shirt rides up with the arms
        if self.cfg.noise_mm > 0:
            v += normals * rng.normal(0, self.cfg.noise_mm / 1000, (len(v), 1)).astype(np.float32)
        if self.cfg.skirt:
            if joints is None:
                raise ValueError("ScanBuilder.scan: skirt subjects need the posed joints")
            for attempt in range(4):  # safety net: vary the skirt if the union is not closed
                skirt = skirt_mesh(v, joints, self.skirt_rig, attempt)
                scan_v, faces, uvs, weld = union_with_skirt(
                    v[self.scan_to_body], self.scan_faces, self.scan_uvs, self.scan_to_body, skirt
                )
                scan_v = separate_coincident(scan_v, faces, weld)
                if is_closed(scan_v, faces, weld):
                    break
            else:
                log.warning("skirt union: the scan is not watertight")
        else:
            scan_v, faces, uvs, weld = v[self.scan_to_body], self.scan_faces, self.scan_uvs, None
        full_faces = faces
        if self.cfg.holes:
            centers = scan_v[rng.choice(len(scan_v), self.cfg.holes, replace=False)]
            inside = np.zeros(len(faces), bool)
            for c in centers:
                inside |= (np.linalg.norm(scan_v[faces] - c, axis=-1) < 0.04).all(1)
            faces = faces[~inside]
        if weld is None:
            scan_n = trimesh.Trimesh(v, self.faces, process=False).vertex_normals[self.scan_to_body]
        else:  # normals of the welded mesh (smooth across UV seams), before any holes
            welded = trimesh.Trimesh(scan_v, weld[full_faces], process=False)
            scan_n = welded.vertex_normals[weld]
        return ScanMesh(scan_v, faces.astype(np.int64), scan_n.astype(np.float32), uvs)


def previous_subject(out: Path) -> list[Path]:
    """The take folders an earlier ``synth`` wrote into ``out`` (removed with --force, together
    with :data:`OWN_FILES`, so that two subjects never mix).

    Anything synth did not write is refused, not deleted: a take folder under ``train/`` or
    ``test/`` with another name or other entries (it would be read as part of the subject).
    Plain files there and everything else in ``out`` are left alone.
    """
    takes = []
    for split in ("train", "test"):
        folder = out / split
        if folder.exists() and not folder.is_dir():
            raise XAvatarError(f"{folder} is a file; synth writes its {split} takes there")
        for child in sorted(folder.iterdir()) if folder.is_dir() else []:
            if not child.is_dir():
                continue
            foreign = sorted(e.name for e in child.iterdir() if e.name not in TAKE_ENTRIES)
            if not _TAKE_RE.match(child.name) or foreign:
                raise XAvatarError(
                    f"{child} was not written by xavatar synth (it holds "
                    f"{', '.join(foreign) or 'a foreign take'}); --force replaces only synth's "
                    f"own takes, so move it out of {out} first"
                )
            takes.append(child)
    for name in OWN_FILES:
        if (out / name).is_dir():
            raise XAvatarError(f"{out / name} is a folder; synth writes a file of that name")
    return takes


def _remove_previous_subject(out: Path, takes: list[Path]) -> None:
    for take in takes:
        shutil.rmtree(take)
    for name in OWN_FILES:
        (out / name).unlink(missing_ok=True)
    if takes:
        log.info("synth --force: replaced the %d takes of the earlier subject in %s", len(takes),
                 out)  # fmt: skip


def synthesize_subject(out: str | Path, cfg: SynthConfig, force: bool = False) -> dict:
    """Write a synthetic subject to ``out``; returns a summary (frames, seconds, bytes).

    With ``force`` into a non-empty folder, an earlier synth subject there is replaced whole
    (:func:`previous_subject`); files synth does not own are kept."""
    _check(cfg)
    out = Path(out)
    require_empty_dir(out, force, "pass --force to write the subject into it anyway")
    previous = previous_subject(out)
    check_writable_dir(out, "--out")
    start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    body = AnnyBody(phenotype=torch.tensor(cfg.phenotype))
    rig = Rig(body)
    builder = ScanBuilder(body, cfg)
    rng = np.random.default_rng(cfg.seed)
    # registration noise draws from its own generator: the scans stay byte-identical
    noisy = cfg.pose_noise_deg > 0 or cfg.expression_noise > 0
    noise_rng = np.random.default_rng([cfg.seed, 10])
    _remove_previous_subject(out, previous)
    gender = "female" if cfg.phenotype[0] >= 0.5 else "male"
    (out / "gender.txt").write_text(gender + "\n")
    import anny

    meta = {
        "format": SUBJECT_FORMAT, "version": SUBJECT_FORMAT_VERSION, "body_model": "anny",
        "shape": list(cfg.phenotype), "gender": gender, "anny_version": anny.__version__,
        "rig": "anny-jaw-105", "params_dir": "ANNY", "frame": "xavatar (metres, Y up, +Z forward)",
    }  # fmt: skip
    (out / "body_model.json").write_text(json.dumps(meta, indent=1))
    if not cfg.skirt:  # skirt scans are unions: their topology changes from frame to frame
        np.save(out / "scan_to_body.npy", builder.scan_to_body.astype(np.int64))
    programs = {"train": TRAIN_PROGRAM[: cfg.train_takes], "test": TEST_PROGRAM[: cfg.test_takes]}
    total = sum(len(p) for p in programs.values())
    takes_meta = []
    n_total = cfg.train_takes * cfg.frames + cfg.test_takes * cfg.test_frames
    bar = Progress(desc="synth", total=n_total, unit="frame")
    for split, program in programs.items():
        n_frames = cfg.frames if split == "train" else cfg.test_frames
        for k, spec in enumerate(program):
            take_dir = out / split / f"Take{k + 1}"
            for sub in ("meshes_pkl", "ANNY") + ((TRUE_PARAMS_DIR,) if noisy else ()):
                (take_dir / sub).mkdir(parents=True, exist_ok=True)
            poses = take_poses(
                rig, spec, n_frames, seed=cfg.seed * 100 + k + (50 if split == "test" else 0)
            )
            params = poses_to_params(body, poses)
            with torch.no_grad():
                output = body(params)
            posed, posed_joints = output.vertices.numpy(), output.joints.numpy()
            reg_params, reg_posed = params, posed
            if noisy:
                reg_params = perturb_registration(
                    params, body, cfg.pose_noise_deg, cfg.expression_noise, noise_rng
                )
                with torch.no_grad():
                    reg_posed = body(reg_params).vertices.numpy()
            reg_fields = params_to_dicts(reg_params)
            frames = list(range(1, n_frames + 1))
            cams = None
            if cfg.rgbd:
                cams = _render_setup(take_dir, posed[0], cfg, len(frames))
            split_id = 0 if split == "train" else 1
            for i, (frame, fields) in enumerate(zip(frames, params_to_dicts(params), strict=True)):
                scan = builder.scan(posed[i], poses[i].rotations, rng, posed_joints[i])
                write_scan_pkl(take_dir / "meshes_pkl" / f"mesh-f{frame:05d}.pkl", scan)
                write_atlas_pkl(take_dir / "meshes_pkl" / f"atlas-f{frame:05d}.pkl", builder.atlas)
                registrations = [("ANNY", reg_fields[i], reg_posed[i])]
                if noisy:
                    registrations.append((TRUE_PARAMS_DIR, fields, posed[i]))
                for sub, values, vertices in registrations:
                    write_params_pkl(take_dir / sub / f"mesh-f{frame:05d}_anny.pkl", values)
                    reg = trimesh.Trimesh(vertices, body.faces.numpy(), process=False)
                    reg.export(take_dir / sub / f"mesh-f{frame:05d}_anny.ply")
                if cams is not None:
                    # its own generator per frame: scans, colour and masks stay byte-identical
                    depth_rng = np.random.default_rng([cfg.seed, 20, split_id, k, frame])
                    _render_frame(take_dir, frame, i, scan, builder.atlas, cams,
                                  cfg.depth_noise_mm, depth_rng)  # fmt: skip
                bar.update(1)
            takes_meta.append({"split": split, "take": take_dir.name, "frames": len(frames),
                               **asdict(spec)})  # fmt: skip
    bar.close()
    seconds = time.perf_counter() - start
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    summary = {"config": asdict(cfg), "style": builder.style, "takes": takes_meta,
               "num_takes": total, "seconds": round(seconds, 2), "bytes": size}  # fmt: skip
    (out / "synth.json").write_text(json.dumps(summary, indent=1))
    return summary


def _render_setup(take_dir: Path, first_frame: np.ndarray, cfg: SynthConfig, n: int):
    """Cameras of a take's ``n`` RGB-D frames: the official orbit of 100 cameras (radius 6 m
    around the first frame's centre, raised by 0.6 × body height), frame i of n using camera
    (25 + round(100 i / n)) mod 100, so that each take goes once around the person (a person
    turning in front of a depth camera).  The official script uses camera (i + 25) mod 100,
    which for a short take sees only a narrow arc and never the person's back.

    Writes ``render/cameras.npz``; returns (K (3, 3), extrinsics (n, 4, 4), width, height,
    z_ref (n,) camera depth of the subject's centre in each frame).
    """
    from xavatar.render.camera import orbit_cameras

    w, h = round(800 * cfg.image_scale), round(1200 * cfg.image_scale)
    center = first_frame.mean(0)
    height = first_frame[:, 1].max() - first_frame[:, 1].min()
    k, ext = orbit_cameras(center, radius=6.0, height=0.6 * height, count=100, width=w, height_px=h)
    i = np.arange(n)
    per_frame = ext[(25 + (200 * i + n) // (2 * n)) % 100]  # round half up, in integers
    z_ref = per_frame[:, 2, :3] @ center + per_frame[:, 2, 3]
    for sub in ("image", "depth", "mask"):
        (take_dir / "render" / sub).mkdir(parents=True, exist_ok=True)
    np.savez(take_dir / "render" / "cameras.npz", intrinsic=k, extrinsic=per_frame)
    return k, per_frame, w, h, z_ref


def depth_sensor_noise(
    depth: np.ndarray,
    normal: np.ndarray,
    rays: np.ndarray,
    z_ref: float,
    std_mm: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Kinect-like corruption of a rendered depth image (``SynthConfig.depth_noise_mm``).

    depth (H, W) camera-z metres, 0 = background; normal (H, W, 3) the surface normals of the
    render; rays (H·W, 3) or (H, W, 3) unit viewing directions → noisy depth (H, W) float32.
    Each foreground pixel gets Gaussian noise of std ``std_mm · (z / z_ref)²`` (the error of a
    structured-light / time-of-flight sensor grows with depth squared) and is dropped (0) with
    probability smoothstep((θ − 60°) / 20°), θ the angle between its normal and its ray: little
    light comes back from surfaces seen edge-on.  Draws two (H, W) arrays from ``rng``.
    """
    fg = depth > 0
    gauss = rng.standard_normal(depth.shape)
    u = rng.random(depth.shape)
    cos = np.abs(np.einsum("hwi,hwi->hw", normal, rays.reshape(normal.shape)))
    t = np.clip((np.degrees(np.arccos(np.clip(cos, 0, 1))) - 60) / 20, 0, 1)
    hole = u < t * t * (3 - 2 * t)
    z = depth.astype(np.float64)
    noisy = z + std_mm / 1000 * (z / z_ref) ** 2 * gauss
    return np.where(fg & ~hole, noisy, 0).astype(np.float32)


def _render_frame(
    take_dir, frame, i, scan: ScanMesh, atlas, cams, depth_noise_mm=0.0, rng=None
) -> None:
    import imageio.v3 as iio

    from xavatar.render.camera import Camera
    from xavatar.render.raycast import render_mesh

    k, ext, w, h, z_ref = cams
    mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    camera = Camera(k, ext[i], w, h)
    r = render_mesh(mesh, camera, face_uvs=scan.uvs[scan.faces], atlas=atlas)
    iio.imwrite(take_dir / "render" / "image" / f"color_{frame:06d}.png", r.color)
    depth = r.depth
    if depth_noise_mm > 0:
        rays = camera.pixel_rays()[1]
        depth = depth_sensor_noise(depth, r.normal, rays, z_ref[i], depth_noise_mm, rng)
    write_depth(take_dir / "render" / "depth" / f"depth_{frame:06d}.tiff", depth)
    iio.imwrite(
        take_dir / "render" / "mask" / f"mask_{frame:06d}.png", r.mask.astype(np.uint8) * 255
    )
