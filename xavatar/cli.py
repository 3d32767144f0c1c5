"""The ``xavatar`` command line: thin wrappers over the Python API.

Every user error ends as one line on stderr (``xavatar: error: ...``) and exit code 2.
"""

import logging
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from xavatar.data.synth.config import SynthConfig
from xavatar.errors import XAvatarError
from xavatar.register.config import RegisterConfig

log = logging.getLogger("xavatar")


def body(
    out: Path,
    model: Literal["anny", "smplx"] = "anny",
    body_model_dir: Path | None = None,
    gender: Literal["neutral", "male", "female"] = "neutral",
    force: bool = False,
) -> None:
    """Export a body model's canonical star-pose mesh for inspection.

    Writes OUT/canonical.ply (part labels as vertex colours: body grey, face orange, left
    hand green, right hand blue, eyes/mouth red), part_labels.npy, skinning_weights.npy and
    body.json (bone names, parents, bone groups, parameter sizes).

    Args:
        out: output folder (created if needed; existing files are kept unless --force).
        model: body model: anny (open, offline default) or smplx (needs --body-model-dir).
        body_model_dir: folder holding SMPLX_<GENDER>.npz (smplx only).
        gender: SMPL-X model gender.
        force: overwrite files of an earlier export in OUT.
    """
    from xavatar.body import create_body_model
    from xavatar.body.export import export_body_model

    body_model = create_body_model(model, body_model_dir, gender=gender)
    path = export_body_model(body_model, out, force=force)
    counts = {k: v["num_vertices"] for k, v in _describe(body_model)["part_labels"].items()}
    log.info(
        "%s: %d vertices, %d bones; part labels %s; written to %s",
        model,
        body_model.num_vertices,
        body_model.num_bones,
        counts,
        path,
    )


def _describe(body_model):
    from xavatar.body.export import body_description

    return body_description(body_model)


def demo(
    out: Path = Path("demo_out"),
    quick: bool = False,
    rgbd: bool = False,
    force: bool = False,
) -> None:
    """The main job on the embedded default (no downloads, CPU is enough).

    Synthesises a clothed, textured subject, fits SMPLX+D, trains X-Avatar and SNARF, animates
    all three on the unseen test takes, evaluates them (CD / CD-MAX / NC / IoU for All, Hands,
    Face) and writes OUT/report.md and OUT/report.html: the table in the layout of the paper's
    Tab. 7, renders beside the ground truth, timings and the hardware.  About 15–30 min on a
    2-core CPU (budget 60); --quick 5–15 min.

    Args:
        out: output folder (a folder of an earlier demo is refreshed; any other non-empty
            folder needs --force, and then only the demo's own entries are replaced).
        quick: a smaller subject and shorter training (≤ 15 min on 2 CPU cores).
        rgbd: the RGB-D comparison (seed Tab. 9): the same subject with one colour + depth
            render per frame; X-Avatar and PINA learn from the renders alone and are measured
            on the full test scans (--quick: ≤ 20 min on 2 CPU cores).
        force: write into a non-empty folder that holds no earlier demo.
    """
    from xavatar.demo import demo_settings, run_demo

    r = run_demo(out, demo_settings(quick, rgbd), force=force)
    for c in r["claims"]:
        log.info("%s: %.2f vs %.2f mm — %s", c["claim"], c["x_avatar"], c["baseline"],
                 "holds" if c["holds"] else "does NOT hold")  # fmt: skip


def synth(
    out: Path,
    config: Annotated[SynthConfig, tyro.conf.arg(name="")] = SynthConfig(),  # noqa: B008
    force: bool = False,
) -> None:
    """Write a synthetic subject in the X-Humans layout from the open Anny body model.

    A clothed, textured subject (loose striped shirt, trousers, shoes, hair; pose-dependent
    folds) with train and test takes whose body motions, hand gestures and facial expressions
    are disjoint; per frame a watertight scan (meshes_pkl/), its texture atlas, the Anny
    registration (ANNY/), and with --rgbd a colour + depth render and cameras.  --minimal writes
    a minimally-clothed subject (the body surface itself).

    Args:
        out: subject folder to create (must be empty unless --force).
        force: write into a non-empty folder (an earlier synth subject there is replaced
            whole; files synth did not write are kept).
    """
    from xavatar.data.synth.subject import synthesize_subject

    summary = synthesize_subject(out, config, force=force)
    frames = sum(t["frames"] for t in summary["takes"])
    log.info(
        "synth: %d takes, %d frames in %.1f s, %.1f MB, written to %s",
        summary["num_takes"],
        frames,
        summary["seconds"],
        summary["bytes"] / 1e6,
        out,
    )


def animate(
    run: Path,
    motion: Path,
    out: Path,
    resolution: int = 256,
    mode: Literal["track", "fast", "exact"] = "track",
    render: bool = False,
    video: bool = False,
    every: int = 1,
    device: str = "cpu",
    force: bool = False,
) -> None:
    """Drive a trained avatar with poses, gestures and expressions; write NNNN_def.ply per frame.

    Args:
        run: a run folder (xavatar train --out, or xavatar baseline ... --out).
        motion: a take folder (SMPLX/*.pkl or ANNY/*.pkl), a folder of .pkl files, or a
            motion file imported on the fly (.bvh, AMASS/GRAB or xavatar .npz, joint-position
            .npz, ARKit .csv; see xavatar motion import).
        out: output folder for the meshes (and PNG / MP4).
        resolution: marching-cubes resolution (multi-resolution from 32³).
        mode: track (canonical surface extracted once per motion, then moved onto each frame's
            iso-surface by secant steps along its normals; re-extracted where that fails),
            fast (marching cubes of the canonical surface every frame, then forward skinning:
            the reference for track) or exact (root finding on a posed grid).
        render: also write a PNG render per frame.
        video: also write animation.mp4 (H.264, through imageio-ffmpeg).
        every: use every n-th frame (≥ 1).
        device: cpu or cuda.
        force: overwrite the meshes, PNGs and video of an earlier run in OUT.
    """
    from xavatar.animate.animator import animate as run_animation

    s = run_animation(run, motion, out, resolution=resolution, mode=mode, render=render,
                      video=video, every=every, device=device, force=force)  # fmt: skip
    log.info("animate: %d frames of the %s run, %.2f s/frame (%s mode, resolution %d where it "
             "applies), written to %s", s["frames"], s["method"], s["seconds_per_frame"], mode,
             resolution, out)  # fmt: skip


def evaluate(
    pred: Path,
    gt: Path,
    split: str = "test",
    json: Path | None = None,
    body_model_dir: Path | None = None,
    samples: int = 10_000,
    force: bool = False,
    views: int = 4,
    image_size: int = 512,
) -> None:
    """CD (mm), CD-MAX, NC and IoU (volumetric and bounding-box) for All / Hands / Face, and
    texture PSNR / SSIM from unshaded renders.

    Args:
        pred: predicted meshes, PRED/<Take>/NNNN_def.ply (as xavatar animate writes them).
        gt: the subject folder with the ground-truth scans.
        split: train or test.
        json: write means and per-frame values to this .json file (and per-frame arrays to
            the .npz of the same name beside it).
        body_model_dir: SMPL-X model folder (smplx subjects; for part labels).
        samples: surface samples per mesh (≥ 1).
        force: overwrite an existing --json file and its .npz.
        views: unshaded views per frame for the texture metrics (PSNR, SSIM over the union of
            both silhouettes; face and hand crops); 0 skips them.
        image_size: side (pixels) of those views.
    """
    from xavatar.eval.evaluate import evaluate as run_evaluation

    r = run_evaluation(pred, gt, split, json, body_model_dir, samples, force, views, image_size)
    m = r["mean"]
    for part in ("all", "hands", "face"):
        texture = (f"  PSNR {m[f'{part}/psnr']:.2f} dB  SSIM {m[f'{part}/ssim']:.3f}"
                   if views else "")  # fmt: skip
        log.info("%-5s CD %.2f mm  CD-MAX %.2f mm  NC %.3f  IoU(vol) %.3f  IoU(bbox) %.3f%s",
                 part, m[f"{part}/cd"], m[f"{part}/cd_max"], m[f"{part}/nc"],
                 m[f"{part}/iou_volume"], m[f"{part}/iou_bbox"], texture)  # fmt: skip


def view(
    run: Annotated[Path | None, tyro.conf.Positional] = None,
    compare: tuple[Path, ...] = (),
    motion: Path | None = None,
    port: int = 8080,
    host: str = "127.0.0.1",
    resolution: int = 48,
    device: str = "cpu",
) -> None:
    """Open runs in a browser viewer: pose with sliders, play a motion, compare side by side.

    Serves http://HOST:PORT/ (this machine only by default) until Ctrl+C.  Needs the viewer
    extra: pip install xavatar[viewer].

    Args:
        run: a run folder, or a demo folder (xavatar demo --out; its runs side by side, on the
            first test take of its subject).
        compare: more run (or demo) folders to show beside RUN.
        motion: a take folder, a take name of the run's subject (e.g. Take1) or a motion file
            (.bvh, AMASS/xavatar .npz, joint .npz, ARKit .csv); its scans are shown beside when
            it is a take with scans.
        port: port to serve on.
        host: address to serve on (0.0.0.0 opens it to the network).
        resolution: marching-cubes resolution once a slider rests (half of it, at least 32, while
            dragging).
        device: cpu or cuda.
    """
    try:
        import viser  # noqa: F401
    except ImportError:
        raise XAvatarError("the viewer needs viser: pip install xavatar[viewer]") from None
    from xavatar.validate import check_device
    from xavatar.viewer.app import view as serve

    check_device(device)
    runs = ([run] if run is not None else []) + list(compare)
    if not runs:
        raise XAvatarError("give a run or demo folder (xavatar view RUN) or --compare RUN_A RUN_B")
    serve(runs, motion, host=host, port=port, resolution=resolution, device=device)


def motion_import(
    file: Annotated[Path, tyro.conf.Positional],
    out: Path,
    body: Literal["anny", "smplx"] = "anny",
    body_model_dir: Path | None = None,
    like: Path | None = None,
    fps: float = 30.0,
    face: Path | None = None,
    force: bool = False,
) -> None:
    """Import a captured motion (BVH, AMASS/GRAB or xavatar npz, joint positions, ARKit CSV).

    Writes the take folder OUT: ANNY/mesh-fXXXXX_anny.pkl + .ply (or SMPLX/…_smplx.pkl + .ply)
    per frame, as xavatar synth writes them and xavatar animate --motion reads them, and
    OUT/import_report.json (skeleton family, what was mapped and left at rest, scale, per-joint
    errors, frames, fps).

    Args:
        file: the motion: .bvh (CMU, Mixamo/MotionBuilder, SMPL-X names, xavatar exports), .npz
            (AMASS/GRAB SMPL-X or SMPL-H, xavatar export, joint positions) or .csv (ARKit face
            curves only).
        out: take folder to write (existing frames are replaced only with --force).
        body: body model to drive: anny (default) or smplx (needs --body-model-dir).
        body_model_dir: folder holding SMPLX_<GENDER>.npz (smplx only).
        like: a subject or run folder whose body shape (and so bone lengths) to use.
        fps: frame rate of the take (the source is resampled).
        face: a Live Link Face CSV whose ARKit curves drive the face (anny: its 52 facial
            actions; smplx: a least-squares map onto expression, jaw and eyes).
        force: overwrite the files of an earlier import in OUT.
    """
    from xavatar.motion.importer import import_motion

    r = import_motion(file, out, body=body, body_model_dir=body_model_dir, like=like, fps=fps,
                      face=face, force=force)  # fmt: skip
    err = r.get("mean_joint_error_mm", {})
    log.info("motion import: %d frames at %g fps (%s skeleton) onto %s, mean joint error body "
             "%s mm, fingers %s mm; written to %s", r["frames"], r["fps"], r.get("family", "face"),
             body, err.get("body", "-"), err.get("fingers", "-"), out)  # fmt: skip


def motion_export(
    take: Annotated[Path, tyro.conf.Positional],
    format: Literal["bvh", "npz"],
    out: Path,
    body_model_dir: Path | None = None,
    like: Path | None = None,
    fps: float | None = None,
    force: bool = False,
) -> None:
    """Export a take folder (ANNY/ or SMPLX/ parameter files) to BVH or AMASS-style npz.

    Args:
        take: the take folder (xavatar motion import --out, or a subject's train|test/TakeN).
        format: bvh (the whole skeleton, centimetres, Y up) or npz (AMASS keys, Z up).
        out: the file to write (.bvh or .npz).
        body_model_dir: folder holding SMPLX_<GENDER>.npz (SMPL-X takes).
        like: a subject or run folder whose body shape to use (default: the take's own).
        fps: frame rate written (default: the take's, else 30).
        force: overwrite OUT.
    """
    from xavatar.motion.export import export_take

    r = export_take(take, format, out, body_model_dir=body_model_dir, like=like, fps=fps,
                    force=force)  # fmt: skip
    log.info("motion export: %d frames of a %s take at %g fps, written to %s", r["frames"],
             r["body"], r["fps"], out)  # fmt: skip


def register(
    data: Path,
    out: Path,
    body: Literal["anny", "smplx"] = "anny",
    body_model_dir: Path | None = None,
    config: Annotated[RegisterConfig, tyro.conf.arg(name="")] = RegisterConfig(),  # noqa: B008
    shape_from: Path | None = None,
    frames: list[int] | None = None,
    force: bool = False,
) -> None:
    """Fit the body model to a subject's own scans (registration, seed §1).

    Renders every scan from a ring of virtual cameras, detects 2D body, hand and face landmarks
    (MediaPipe Holistic: pip install 'xavatar[register]'), triangulates them, and fits the body
    model in stages (orientation, body pose, scan surface, hands, face and expression).  Writes
    a complete subject to OUT (scans linked, the estimated shape, per-frame parameter files and
    registration meshes) on which xavatar train runs unchanged, and OUT/register_report.json.

    Args:
        data: a subject folder in the X-Humans layout with scans (train|test/TakeN/meshes_pkl)
            and no registrations; gender.txt is used when present.  Nothing is written into it.
        out: the registered subject folder to create (must be empty unless --force).
        body: body model to fit: anny (default, offline) or smplx (needs --body-model-dir).
        body_model_dir: folder holding SMPLX_<GENDER>.npz (smplx only).
        shape_from: a minimally clothed subject folder of the same person to estimate the shape
            from (default: the first frames of DATA).
        frames: register only these frame ids of every take.
        force: write into a non-empty OUT.
    """
    from xavatar.register.pipeline import register_subject

    r = register_subject(data, out, body=body, body_model_dir=body_model_dir, config=config,
                         shape_from=shape_from, frames=frames, force=force)  # fmt: skip
    log.info("register: %d frames in %.0f s (%.1f s/frame), shape %s; written to %s",
             len(r["frames"]), r["seconds"], r["seconds_per_frame"], r["shape"]["shape"],
             out)  # fmt: skip


MOTION_COMMANDS = {"import": motion_import, "export": motion_export}


def _subcommand(group: str, kind: str, choices: dict[str, str], argv: list[str]) -> str | None:
    """The chosen member of a command group (``xavatar motion import``, ``xavatar baseline
    snarf``); None after printing the group's usage for ``--help``.  ``choices``: name → one
    line; no name at all is a usage error (exit 2), an unknown one a one-line error."""
    if not argv or argv[0] in ("-h", "--help"):
        width = max(map(len, choices))
        lines = "\n".join(f"  {n:<{width}}  {text}" for n, text in choices.items())
        print(f"usage: xavatar {group} {{{','.join(choices)}}} [OPTIONS]\n\n{lines}")  # noqa: T201
        if not argv:
            raise SystemExit(2)
        return None
    if argv[0] not in choices:
        raise XAvatarError(f"unknown {kind} {argv[0]!r}; choose from {', '.join(choices)}")
    return argv[0]


def _motion_command(argv: list[str]) -> None:
    choices = {n: _summary(f) for n, f in MOTION_COMMANDS.items()}
    name = _subcommand("motion", "motion command", choices, argv)
    if name is not None:
        _parse(MOTION_COMMANDS[name], argv[1:], f"xavatar motion {name}")


def _fit_command(method_name: str, argv: list[str], prog: str) -> None:
    """``xavatar train`` / ``xavatar baseline NAME``: the command line is generated from the
    method's fit-args dataclass, whose defaults are the chosen ``--preset`` (or, with
    ``--resume``, the run's own config.json), so every config field can be overridden."""
    import argparse

    from xavatar.methods import get_method
    from xavatar.methods.base import fit_with_args

    method = get_method(method_name)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=method.default_preset)
    pre.add_argument("--mode", default="scan")
    pre.add_argument("--resume", action="store_true")
    pre.add_argument("--out")
    known, _ = pre.parse_known_args(argv)
    if hasattr(method, "rgbd_presets"):  # a neural method: --mode picks the preset set
        # an unknown --mode gets the scan defaults here and tyro's "invalid choice" below
        mode = known.mode if known.mode in ("scan", "rgbd") else "scan"
        default = method.default_args(known.preset, mode)
    else:
        default = method.default_args(known.preset)
    if known.resume and any(a == "--preset" or a.startswith("--preset=") for a in argv):
        raise XAvatarError("--resume continues a run with its own settings; leave out --preset")
    if known.resume and known.out:
        default.config = _resumed_config(method, Path(known.out)) or default.config
    args = _parse(method.fit_args, argv, prog, default=default, description=method.description)
    summary = fit_with_args(method, args)
    log.info("%s: %s, written to %s", prog, method.describe(summary), args.out)


def _parse(target, argv: list[str], prog: str, **kwargs):
    """``tyro.cli`` with its usage errors (an unknown flag, a bad choice) as one line."""
    import contextlib
    import io

    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            result = tyro.cli(target, args=argv, prog=prog, **kwargs)
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise XAvatarError(f"{_one_line(captured.getvalue())} (see `{prog} --help`)") from None
        sys.stderr.write(captured.getvalue())
        raise
    sys.stderr.write(captured.getvalue())  # warnings of a successful parse
    return result


def _one_line(text: str) -> str:
    """The title and message of tyro's error panel (rich draws it with box characters on a
    terminal, with dashes elsewhere) as one line, without the help hint."""
    import re

    blocks: list[list[str]] = [[]]
    for line in text.splitlines():
        inner = line.strip().strip("│╭╮╰╯|").strip()
        if re.search(r"[─-]{3,}", inner):  # a rule, or a title drawn into the top rule
            title = inner.strip("─- ")
            blocks += [[title], []] if title else [[]]
        elif inner:
            blocks[-1].append(inner)
    texts = [" ".join(b) for b in blocks if b and not b[0].startswith("For full helptext")]
    return ": ".join(" ".join(t.split()) for t in texts) or "invalid arguments"


def _resumed_config(method, out: Path):
    """The config a run folder was fitted with (None if it holds no readable run)."""
    from xavatar.run import read_run_record

    try:
        record = read_run_record(out)
    except XAvatarError:
        return None  # the fit itself reports what is wrong with the folder
    return method.config_from_dict(record.config) if record.method == method.name else None


def _usage(commands: dict[str, str]) -> str:
    width = max(map(len, commands))
    lines = [f"  {name:<{width}}  {text}" for name, text in commands.items()]
    return (
        "usage: xavatar COMMAND [OPTIONS]\n\nAnimatable, textured, expressive human avatars.\n\n"
        "commands:\n" + "\n".join(lines) + "\n\n`xavatar COMMAND --help` lists its options."
    )


FUNCTIONS = {"body": body, "synth": synth, "register": register, "animate": animate,
             "evaluate": evaluate, "demo": demo, "view": view}  # fmt: skip
#: Methods reachable as ``xavatar baseline NAME``.
BASELINES = ("snarf", "smplx-d")
#: ``xavatar baseline pina``: SNARF's configuration in RGB-D mode (seed Tab. 9).
PINA = "pina"


def _summary(fn) -> str:
    return (fn.__doc__ or "").strip().splitlines()[0]


def _dispatch(argv: list[str]) -> None:
    commands = {
        "body": _summary(body),
        "synth": _summary(synth),
        "train": "Learn an X-Avatar from posed scans or RGB-D (every preset field is a flag).",
        "baseline": f"Fit a baseline of the paper's comparison ({', '.join(BASELINES)}, {PINA}).",
        "animate": _summary(animate),
        "evaluate": _summary(evaluate),
        "motion": "Import captured motion (BVH, AMASS npz, joints, ARKit CSV) or export a take.",
        "register": _summary(register),
        "demo": _summary(demo),
        "view": _summary(view),
    }
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(commands))  # noqa: T201
        if not argv:
            raise SystemExit(2)
        return
    cmd, rest = argv[0], argv[1:]
    if cmd == "train":
        _fit_command("xavatar", rest, "xavatar train")
    elif cmd == "baseline":
        from xavatar.methods import get_method

        choices = {n: get_method(n).description for n in BASELINES}
        choices[PINA] = "PINA baseline (RGB-D, seed Tab. 9): xavatar baseline snarf --mode rgbd"
        name = _subcommand("baseline", "baseline", choices, rest)
        if name == PINA:
            if any(a == "--mode" or a.startswith("--mode=") for a in rest[1:]):
                raise XAvatarError("baseline pina is RGB-D only; leave out --mode")
            _fit_command("snarf", ["--mode", "rgbd", *rest[1:]], "xavatar baseline pina")
        elif name is not None:
            _fit_command(name, rest[1:], f"xavatar baseline {name}")
    elif cmd == "motion":
        _motion_command(rest)
    elif cmd in FUNCTIONS:
        _parse(FUNCTIONS[cmd], rest, f"xavatar {cmd}")
    else:
        raise XAvatarError(f"unknown command {cmd!r}; choose from {', '.join(commands)}")


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        _dispatch(sys.argv[1:] if argv is None else list(argv))
    except XAvatarError as exc:
        print(f"xavatar: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    except KeyboardInterrupt:
        print("xavatar: interrupted", file=sys.stderr)  # noqa: T201
        return 130
    except SystemExit as exc:  # tyro / argparse: --help (0) or a usage error (2)
        return exc.code if isinstance(exc.code, int) else 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
