"""``xavatar demo``: the whole product on the embedded default, no downloads.

synthesise a subject → fit every registered method (:data:`xavatar.methods.METHODS`: SMPLX+D,
SNARF, X-Avatar) → animate each on the unseen test takes → evaluate → render frames side by side
with the ground truth → report.

``--rgbd`` (seed Tab. 9): the same subject with one colour + depth render per frame; X-Avatar
and PINA (SNARF in RGB-D mode) learn from those renders alone and are measured on the full
test scans.

Output folder::

    OUT/subject/                  the synthetic subject (X-Humans layout)
    OUT/runs/{xavatar,snarf,smplx-d}/   (--rgbd: xavatar and snarf, the latter being PINA)
    OUT/pred/<method>/<Take>/NNNN_def.ply
    OUT/metrics/<method>.json     (+ .npz per-frame arrays)
    OUT/renders/*.png             GT | SMPLX+D | SNARF | X-Avatar
    OUT/report.md, report.html, results.json
    OUT/xavatar-demo.json         marker: this folder holds a demo (re-running refreshes it)
"""

import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from xavatar.data.synth.config import SynthConfig
from xavatar.errors import XAvatarError

log = logging.getLogger(__name__)
MARKER = "xavatar-demo.json"
OWNED = (
    "subject",
    "runs",
    "pred",
    "metrics",
    "renders",
    "report.md",
    "report.html",
    "results.json",
)


@dataclass
class DemoSettings:
    """Sizes of one demo run."""

    synth: SynthConfig = field(default_factory=SynthConfig)
    preset: str = "quick"
    """Preset of every method that has one of this name (the others use their default)."""
    steps: int = 600
    """Training steps of the neural methods (X-Avatar and SNARF: the same for both)."""
    resolution: int = 256
    """Marching-cubes resolution of the animated meshes."""
    samples: int = 10_000
    """Surface samples per mesh in the metrics."""
    views: int = 4
    """Unshaded views per test frame of the texture metrics (PSNR, SSIM)."""
    image_size: int = 512
    """Side (pixels) of those views."""
    renders: int = 2
    """Test frames rendered side by side with the ground truth."""
    overrides: dict = field(default_factory=dict)
    """Config fields changed for every method that has them, as dotted names (e.g.
    {"train.points_per_frame": 500} for both neural methods)."""
    method_overrides: dict = field(default_factory=dict)
    """Config fields changed for one method only, applied after ``overrides``: {method name:
    {dotted name: value}}; a name that method's config lacks is an error."""
    rgbd: bool = False
    """The RGB-D comparison: the neural methods in RGB-D mode (X-Avatar vs PINA), trained on
    the subject's renders (``synth.rgbd`` must be on)."""


DEMO_PRESETS = {
    # The subject wears a skirt (a loose garment that bridges the legs, as in X-Humans): without
    # one every synthetic garment is an offset of the body surface, which SMPLX+D reproduces
    # by construction and which would say nothing about the methods.
    # 2-core CPU, ≤ 15 min: a smaller subject (48 train / 12 test frames), short training.
    # Every implicit method is evaluated at the same resolution (192³ quick, 384³ default):
    # tracked animation (animate --mode track) makes that affordable.
    "quick": DemoSettings(
        SynthConfig(frames=16, test_frames=6, skirt=True),
        steps=135,
        resolution=192,
        overrides={"train.points_per_frame": 1000, "train.rgb_start": 30},
    ),
    # 2-core CPU, ≤ 60 min: more train frames (72) and steps, the quick preset with a cosine
    # decay of the rate to 0.1× (at 400 steps a constant rate costs held-out accuracy; at 135 the
    # decay costs the late-starting texture 1.5 dB).  Its test scans are the quick demo's (same
    # takes and frame count: synth draws nothing at random for them), so "longer training makes
    # nothing worse" compares the same 12 frames (tests/test_demo.py).
    # X-Avatar's geometry and skinning at a quarter of the quick rate (2.5e-4), its texture
    # at the quick rate (2e-3): with the scans prior the extra steps pay in the texture, while
    # at the quick rate they move the geometry away from its start (the hands and the face
    # drift; docs/evaluation.md, twelfth pass).  SNARF keeps the shared rate (not measured).
    # Meshed at 384³ (a 4.7 mm voxel over the canonical box; a finger is 15 mm wide), with
    # X-Avatar's hands left to the scans prior (residual gain 0, quick preset 0.1): at 384³ the
    # residual's small bumps on the fingers show (Hands CD 0.80 at 256³ → 0.86 at 384³ with
    # gain 0.1, 0.57 with gain 0; thirteenth pass).
    "default": DemoSettings(
        SynthConfig(skirt=True, test_frames=6), steps=400, resolution=384,
        overrides={"train.lr_final": 0.1},
        method_overrides={"xavatar": {"train.lr": 2.5e-4, "train.texture_lr_scale": 8.0,
                                      "model.residual_scale_hands": 0.0}},
    ),
}


#: The RGB-D demo: the scan demo's subject and budget, plus one colour + depth render per frame
#: (half the official 800 × 1200 size in the quick one).  The RGB-D presets sample 1500 cloud
#: points per frame; the scan demos' point-count override does not apply to them.
RGBD_DEMO_PRESETS = {
    name: replace(
        p,
        synth=replace(p.synth, rgbd=True, image_scale=0.5 if name == "quick" else 1.0),
        # the colour schedule of the scan demo before issue 11, until measured in RGB-D mode
        overrides={**{k: v for k, v in p.overrides.items() if k != "train.points_per_frame"},
                   "train.rgb_start": {"quick": 75, "default": 150}[name]},
        method_overrides={},  # the default demo's X-Avatar rates were measured on scans only
        resolution={"quick": 192, "default": 256}[name],  # as measured in RGB-D mode
        rgbd=True,
    )  # fmt: skip
    for name, p in DEMO_PRESETS.items()
}


def demo_methods(settings: "DemoSettings") -> list[tuple[str, str, object, str]]:
    """(run key, display name, method, mode) of every method the demo compares, baselines
    first: all registered methods on scans, or the neural ones in RGB-D mode."""
    from xavatar.methods import METHODS

    if not settings.rgbd:
        return [(key, m.display_name, m, "scan") for key, m in METHODS.items()]
    return [(key, m.rgbd_display_name, m, "rgbd") for key, m in METHODS.items()
            if hasattr(m, "rgbd_presets")]  # fmt: skip


def _prepare(out: Path, force: bool) -> None:
    marker = out / MARKER
    if out.exists() and not out.is_dir():
        raise XAvatarError(f"--out {out} is a file")
    if out.exists() and any(out.iterdir()) and not marker.exists() and not force:
        raise XAvatarError(
            f"{out} is not empty and holds no earlier demo; pass --force or pick --out"
        )
    if marker.exists() or force:  # an earlier demo: only our own entries are removed
        for name in OWNED:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def method_config(method, settings: DemoSettings, mode: str = "scan"):
    """A method's config in the demo: its preset of the demo's name (or its default) for
    ``mode``, the demo's step count where it trains in steps, and the demo's overrides where
    they apply, then the demo's overrides of this method (``settings.method_overrides``)."""
    from xavatar.methods import METHODS, set_fields

    preset = settings.preset if settings.preset in method.presets else None
    config = method.config(preset, mode) if mode != "scan" else method.config(preset)
    steps = {"train.steps": settings.steps, "train.val_every": settings.steps}
    set_fields(config, {**steps, **settings.overrides}, strict=False)
    unknown = set(settings.method_overrides) - set(METHODS)
    if unknown:
        raise XAvatarError(f"method_overrides name no method: {', '.join(sorted(unknown))}")
    set_fields(config, settings.method_overrides.get(method.name, {}), strict=True)
    return config


def _render_row(gt_take, frame: int, pred_files: dict[str, Path], path: Path) -> None:
    """GT scan and each method's mesh of one frame, same camera, side by side with captions."""
    import imageio.v3 as iio
    import trimesh
    from PIL import Image, ImageDraw

    from xavatar.animate.animator import front_camera
    from xavatar.data.xhumans import colored_scan
    from xavatar.render.raycast import render_mesh

    gt = colored_scan(gt_take, frame)
    cam = front_camera(gt.bounds, width=256, height=384)
    tiles = [("ground truth", gt)]
    tiles += [
        (name, trimesh.load(p, process=False, force="mesh")) for name, p in pred_files.items()
    ]
    images = []
    for name, mesh in tiles:
        img = Image.fromarray(
            render_mesh(mesh, cam, shading="lambert", background=(255, 255, 255)).color
        )
        ImageDraw.Draw(img).text((8, 8), name, fill=(0, 0, 0))
        images.append(np.asarray(img))
    iio.imwrite(path, np.concatenate(images, axis=1))


def _render_crops(gt_take, frame: int, pred_files: dict[str, Path], labels: np.ndarray,
                  path: Path) -> None:  # fmt: skip
    """Face and right-hand close-ups of one frame, unshaded (what the texture metrics see):
    the scan from its atlas, then each method's vertex colours."""
    import imageio.v3 as iio
    import trimesh

    from xavatar.data.xhumans import read_atlas_pkl, read_scan_pkl
    from xavatar.eval.images import crop_sheet

    scan = read_scan_pkl(gt_take.mesh_file(frame))
    atlas_file = gt_take.atlas_file(frame)
    atlas = read_atlas_pkl(atlas_file) if atlas_file.exists() else None
    gt = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    reg = np.asarray(trimesh.load(gt_take.registration_ply(frame), process=False).vertices)
    tiles = [("ground truth", gt, atlas, scan.uvs)]
    tiles += [(name, trimesh.load(p, process=False, force="mesh"), None, None)
              for name, p in pred_files.items()]  # fmt: skip
    iio.imwrite(path, crop_sheet(tiles, reg, labels))


def run_demo(out: str | Path, settings: DemoSettings | None = None, force: bool = False) -> dict:
    """Run every stage; returns the results dict also written to ``results.json``."""
    from xavatar.animate.animator import animate
    from xavatar.data.synth.subject import synthesize_subject
    from xavatar.data.xhumans import Subject
    from xavatar.eval.evaluate import evaluate
    from xavatar.eval.report import RGBD_CLAIMS, SCAN_CLAIMS, claims, hardware, write_report

    settings = settings or DEMO_PRESETS["default"]
    if settings.rgbd and not settings.synth.rgbd:
        raise XAvatarError("the RGB-D demo needs a subject with RGB-D renders (synth.rgbd)")
    out = Path(out)
    entries = demo_methods(settings)
    # every config first: a bad override stops the demo before the folder is touched
    configs = {key: method_config(method, settings, mode) for key, _, method, mode in entries}
    _prepare(out, force)
    (out / MARKER).write_text(json.dumps({"settings": asdict(settings)}, indent=1))
    t_start = time.perf_counter()
    stages = 5 + len(entries)  # synth, one fit per method, animate, evaluate, render, report
    stage = iter(range(1, stages + 1))

    def announce(text: str) -> None:
        log.info(
            "demo [%d/%d] %s (%.0f s so far)",
            next(stage),
            stages,
            text,
            time.perf_counter() - t_start,
        )

    subject_dir = out / "subject"
    announce("synthesising the subject")
    synth = synthesize_subject(subject_dir, settings.synth)
    subject = Subject.open(subject_dir)
    test_takes = subject.all_takes("test")
    n_test = sum(len(t.frames) for t in test_takes)

    names = {key: name for key, name, _, _ in entries}
    timings: dict[str, dict] = {name: {} for name in names.values()}
    runs = out / "runs"
    for key, name, method, mode in entries:
        announce(f"fitting {name} ({'RGB-D: ' if mode == 'rgbd' else ''}{method.description})")
        options = {"mode": mode} if mode != "scan" else {}
        s = method.fit(subject_dir, runs / key, configs[key], **options)
        t = timings[name]
        t["train_seconds"] = s["seconds"]
        if "steps" in s:  # trained in steps (the neural methods)
            t.update(train_steps=s["steps"], train_s_per_it=s["s_per_it"],
                     val_accuracy=s["val_accuracy"])  # fmt: skip
            if s.get("val_surface_mm") is not None:
                t["val_surface_mm"] = s["val_surface_mm"]

    announce(f"animating the {n_test} unseen test frames with every method")
    preds = out / "pred"
    for key, name in names.items():
        per_frame = []
        for take in test_takes:
            a = animate(
                runs / key, take.path, preds / key / take.name, resolution=settings.resolution
            )
            per_frame.append(a["seconds_per_frame"])
        timings[name]["animate_s_per_frame"] = float(np.mean(per_frame))
        if "train_steps" in timings[name]:  # an implicit surface: marching cubes
            timings[name]["resolution"] = settings.resolution

    announce("evaluating against the ground-truth scans")
    means = {}
    for key, name in names.items():
        r = evaluate(
            preds / key,
            subject_dir,
            "test",
            out / "metrics" / f"{key}.json",
            samples=settings.samples,
            views=settings.views,
            image_size=settings.image_size,
        )
        means[name] = r["mean"]

    announce("rendering test frames beside the ground truth")
    from xavatar.data.subject_body import open_subject_body

    labels = open_subject_body(subject, None, None).part_labels.numpy()
    renders = []
    (out / "renders").mkdir(exist_ok=True)
    picks = [(t, t.frames[0]) for t in test_takes][: settings.renders]
    if len(picks) < settings.renders and test_takes:  # one take: spread over its frames
        t = test_takes[0]
        idx = np.linspace(0, len(t.frames) - 1, settings.renders).round().astype(int)
        picks = [(t, t.frames[i]) for i in sorted(set(idx.tolist()))]
    for take, frame in picks:
        k = take.frames.index(frame)
        files = {name: preds / key / take.name / f"{k:04d}_def.ply" for key, name in names.items()}
        rel = f"renders/{take.name}_{frame:05d}.png"
        _render_row(take, frame, files, out / rel)
        renders.append(rel)
        if take.registration_ply(frame).exists():
            crops = f"renders/{take.name}_{frame:05d}_face_hand.png"
            _render_crops(take, frame, files, labels, out / crops)
            renders.append(crops)

    announce("writing the report")
    title = ("xavatar demo --rgbd: X-Avatar vs PINA from one RGB-D view per frame"
             if settings.rgbd else "xavatar demo: X-Avatar vs SNARF vs SMPLX+D on a synthetic "
             "subject")  # fmt: skip
    results = {
        "title": title,
        "comparison": "rgbd" if settings.rgbd else "scan",
        "subject": str(subject_dir),
        "frames": n_test,
        "settings": _settings_text(settings, synth),
        "means": means,
        "timings": timings,
        "renders": renders,
        "render_columns": ["ground truth", *names.values()],
        "hardware": hardware(),
        "total_seconds": time.perf_counter() - t_start,
    }
    md, page = write_report(out, results)
    results["claims"] = claims(means, RGBD_CLAIMS if settings.rgbd else SCAN_CLAIMS)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    log.info("demo done in %.0f s: %s and %s", results["total_seconds"], md, page)
    return results


def _settings_text(settings: DemoSettings, synth: dict) -> str:
    c = settings.synth
    frames = f"{c.train_takes}×{c.frames} train / {c.test_takes}×{c.test_frames} test frames"
    extra = f", overrides {settings.overrides}" if settings.overrides else ""
    for name, fields in settings.method_overrides.items():
        extra += f", {name} only {fields}"
    if settings.rgbd:
        w, h = round(800 * c.image_scale), round(1200 * c.image_scale)
        frames += f", one {w}×{h} RGB-D view per frame (training input); full scans for the metrics"
    neural = "X-Avatar and PINA (RGB-D mode)" if settings.rgbd else "X-Avatar and SNARF"
    return (
        f"{frames}; preset {settings.preset}, {settings.steps} steps for {neural}"
        f"{extra}; marching cubes {settings.resolution}³; {settings.samples} samples per mesh; "
        f"subject synthesised in {synth['seconds']:.1f} s"
    )


def demo_settings(quick: bool, rgbd: bool = False) -> DemoSettings:
    p = (RGBD_DEMO_PRESETS if rgbd else DEMO_PRESETS)["quick" if quick else "default"]
    return replace(p, synth=replace(p.synth), overrides=dict(p.overrides),
                   method_overrides={k: dict(v) for k, v in p.method_overrides.items()})
