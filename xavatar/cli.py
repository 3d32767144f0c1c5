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
    force: bool = False,
) -> None:
    """The main job on the embedded default (no downloads, CPU is enough).

    Synthesises a clothed, textured subject, fits SMPLX+D, trains X-Avatar and SNARF, animates
    all three on the unseen test takes, evaluates them (CD / CD-MAX / NC / IoU for All, Hands,
    Face) and writes OUT/report.md and OUT/report.html: the table in the layout of the paper's
    Tab. 7, renders beside the ground truth, timings and the hardware.  About 60 min on a
    2-core CPU; --quick about 15 min.

    Args:
        out: output folder (a folder of an earlier demo is refreshed; any other non-empty
            folder needs --force, and then only the demo's own entries are replaced).
        quick: a smaller subject and shorter training (≤ 15 min on 2 CPU cores).
        force: write into a non-empty folder that holds no earlier demo.
    """
    from xavatar.demo import demo_settings, run_demo

    r = run_demo(out, demo_settings(quick), force=force)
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
        force: write into a non-empty folder.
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


def train(
    data: Path,
    out: Path,
    mode: Literal["scan", "rgbd"] = "scan",
    body: Literal["anny", "smplx"] | None = None,
    body_model_dir: Path | None = None,
    preset: str = "quick",
    max_steps: int | None = None,
    device: str = "cpu",
    seed: int = 0,
    resume: bool = False,
    force: bool = False,
) -> None:
    """Learn an avatar from a subject's posed scans (X-Humans layout).

    Writes OUT/config.json, OUT/checkpoints/last.pt, OUT/log.csv (losses, s/it, points/s) and
    OUT/val.csv (held-out occupancy accuracy on the test takes).  Multi-GPU: launch with
    `torchrun --nproc-per-node K -m xavatar.cli train ...` (PyTorch DDP).

    Args:
        data: subject folder (train/ and test/ takes).
        out: run folder (must be empty unless --resume or --force).
        mode: scan (occupancy from textured scans); rgbd is a later issue.
        body: body model; default: the one the subject is registered with.
        body_model_dir: folder with SMPLX_<GENDER>.npz (smplx subjects).
        preset: quick (2-core CPU, minutes) or paper (the published sizes, GPU).
        max_steps: stop after this many steps (default: the preset's).
        device: cpu or cuda.
        seed: random seed (sampling and initialisation).
        resume: continue the run in OUT from its last checkpoint.
        force: restart into a non-empty OUT.
    """
    from xavatar.train.trainer import train as run_training

    s = run_training(data, out, mode=mode, body=body, body_model_dir=body_model_dir,
                     preset=preset, max_steps=max_steps, device=device, seed=seed,
                     resume=resume, force=force)  # fmt: skip
    log.info(
        "train: %d steps, %.1f s, median %.2f s/it, loss %.4f → %.4f, held-out accuracy %s",
        s["steps"],
        s["seconds"],
        s["s_per_it"] or 0,
        s["first_loss"] or 0,
        s["last_loss"] or 0,
        f"{s['val_accuracy']:.4f}" if s["val_accuracy"] is not None else "n/a",
    )


def baseline(
    method: tyro.conf.Positional[Literal["smplx-d", "snarf"]],
    data: Path,
    out: Path,
    body: Literal["anny", "smplx"] | None = None,
    body_model_dir: Path | None = None,
    preset: str = "quick",
    max_steps: int | None = None,
    device: str = "cpu",
    seed: int = 0,
    force: bool = False,
) -> None:
    """Fit a baseline of the paper's comparison; the run folder works with animate/evaluate.

    smplx-d: the body model plus one mean rest-space offset per vertex, fitted to the train
    scans (seconds).  snarf: the training pipeline with all-bone initialisation, no part-aware
    sampling, body-only conditioning and no hand/face skinning supervision (as long as train).

    Args:
        method: smplx-d or snarf.
        data: subject folder (train/ and test/ takes).
        out: run folder (must be empty unless --force).
        body: body model; default: the one the subject is registered with.
        body_model_dir: folder with SMPLX_<GENDER>.npz (smplx subjects).
        preset: snarf only: quick or paper.
        max_steps: snarf only: stop after this many steps.
        device: snarf only: cpu or cuda.
        seed: snarf only: random seed.
        force: overwrite a non-empty OUT.
    """
    if method == "smplx-d":
        from xavatar.train.displacements import train_displacements

        s = train_displacements(data, out, body=body, body_model_dir=body_model_dir, force=force)
        log.info("baseline smplx-d: fitted in %.1f s, mean offset %.1f mm, written to %s",
                 s["seconds"], s["mean_offset_mm"], out)  # fmt: skip
        return
    from xavatar.train.trainer import train as run_training

    s = run_training(data, out, body=body, body_model_dir=body_model_dir, preset=preset,
                     max_steps=max_steps, device=device, seed=seed, force=force,
                     method="snarf")  # fmt: skip
    log.info("baseline snarf: %d steps, %.1f s, median %.2f s/it, written to %s",
             s["steps"], s["seconds"], s["s_per_it"] or 0, out)  # fmt: skip


def animate(
    run: Path,
    motion: Path,
    out: Path,
    resolution: int = 256,
    mode: Literal["fast", "exact"] = "fast",
    render: bool = False,
    video: bool = False,
    every: int = 1,
    device: str = "cpu",
    force: bool = False,
) -> None:
    """Drive a trained avatar with poses, gestures and expressions; write NNNN_def.ply per frame.

    Args:
        run: a run folder (xavatar train --out, or xavatar baseline ... --out).
        motion: a take folder (SMPLX/*.pkl or ANNY/*.pkl), a folder of .pkl files, or an
            AMASS/GRAB .npz file.
        out: output folder for the meshes (and PNG / MP4).
        resolution: marching-cubes resolution (multi-resolution from 32³).
        mode: fast (forward-skin the canonical mesh) or exact (root finding on a posed grid).
        render: also write a PNG render per frame.
        video: also write animation.mp4.
        every: use every n-th frame.
        device: cpu or cuda.
        force: overwrite meshes of an earlier run in OUT.
    """
    from xavatar.animate.animator import animate as run_animation

    s = run_animation(run, motion, out, resolution=resolution, mode=mode, render=render,
                      video=video, every=every, device=device, force=force)  # fmt: skip
    how = (
        "smplx-d: posed body mesh"
        if s["method"] == "smplx-d"
        else (f"{mode} mode, resolution {resolution}")
    )
    log.info("animate: %d frames, %.2f s/frame (%s), written to %s", s["frames"],
             s["seconds_per_frame"], how, out)  # fmt: skip


def evaluate(
    pred: Path,
    gt: Path,
    split: str = "test",
    json: Path | None = None,
    body_model_dir: Path | None = None,
    samples: int = 10_000,
    force: bool = False,
) -> None:
    """CD (mm), CD-MAX, NC and IoU (volumetric and bounding-box) for All / Hands / Face.

    Args:
        pred: predicted meshes, PRED/<Take>/NNNN_def.ply (as xavatar animate writes them).
        gt: the subject folder with the ground-truth scans.
        split: train or test.
        json: write means and per-frame values here (and per-frame arrays to the .npz beside).
        body_model_dir: SMPL-X model folder (smplx subjects; for part labels).
        samples: surface samples per mesh.
        force: overwrite an existing --json file.
    """
    from xavatar.eval.evaluate import evaluate as run_evaluation

    r = run_evaluation(pred, gt, split, json, body_model_dir, samples, force)
    m = r["mean"]
    for part in ("all", "hands", "face"):
        log.info("%-5s CD %.2f mm  CD-MAX %.2f mm  NC %.3f  IoU(vol) %.3f  IoU(bbox) %.3f", part,
                 m[f"{part}/cd"], m[f"{part}/cd_max"], m[f"{part}/nc"], m[f"{part}/iou_volume"],
                 m[f"{part}/iou_bbox"])  # fmt: skip


COMMANDS = {
    "animate": animate,
    "evaluate": evaluate,
    "baseline": baseline,
    "body": body,
    "train": train,
    "demo": demo,
    "synth": synth,
}


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        tyro.extras.subcommand_cli_from_dict(
            COMMANDS, args=argv, prog="xavatar",
            description="Animatable, textured, expressive human avatars.",
        )  # fmt: skip
    except XAvatarError as exc:
        print(f"xavatar: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    except KeyboardInterrupt:
        print("xavatar: interrupted", file=sys.stderr)  # noqa: T201
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
