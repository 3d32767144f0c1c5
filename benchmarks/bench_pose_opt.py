"""Robustness to noisy registrations (seed §5.6, Tab. 10) on a minimally clothed synthetic
subject (``synth --minimal``, the GRAB analogue): its registrations perturbed by Gaussian
rotation noise on every body, finger and jaw joint (``synth --pose-noise-deg``), scans unchanged.

Rows (reconstruction of the train frames, evaluated against the scans on the train split):

* ``noisy input`` — the noisy registration mesh itself;
* ``ours w/o pose opt.`` — X-Avatar (quick) trained on the noisy subject, posed with the noisy
  registrations it was given;
* ``ours with pose opt.`` — the same with ``--train.optimize-poses``, posed with its refined
  parameters (``RUN/refined_params/``);
* ``ours without noise`` — X-Avatar trained on the noise-free subject of the same seed.

Part labels come from the noise-free subject's registrations (its scans are byte-identical).
Also reports how far the noisy and the refined poses are from the true ones (mean joint-rotation
and joint-position errors).  Writes benchmarks/results/pose_opt.json.

    python benchmarks/bench_pose_opt.py [--steps 140] [--frames 4] [--noise-deg 2] [--note TEXT]
"""

import argparse
import json
import logging
import platform
import shutil
import tempfile
import time
from pathlib import Path

import torch

from xavatar.animate.animator import animate
from xavatar.data.params import anny_sizes, params_from_dicts, read_take_params
from xavatar.data.subject_body import open_subject_body
from xavatar.data.synth.config import SynthConfig
from xavatar.data.synth.subject import TRUE_PARAMS_DIR, synthesize_subject
from xavatar.data.xhumans import Subject, read_params_pkl
from xavatar.eval.evaluate import evaluate
from xavatar.methods import get_method, set_fields
from xavatar.train.poses import pose_errors, refined_take

ROWS = {
    "noisy_input": "Noisy input (the registration mesh itself)",
    "no_pose_opt": "Ours (w noise, w/o pose opt.)",
    "pose_opt": "Ours (w noise, w pose opt.)",
    "no_noise": "Ours (w/o noise)",
}
#: Seed Tab. 10 (GRAB S1, 2° noise): CD All / Hands (mm) per row, for orientation.
PAPER = {"noisy_input": (9.60, 23.83), "no_pose_opt": (5.02, 18.62), "pose_opt": (3.85, 1.93),
         "no_noise": (0.94, 0.79)}  # fmt: skip
KEYS = [f"{p}/{m}" for m in ("cd", "cd_max", "nc", "iou_volume") for p in ("all", "hands", "face")]


def _params(files, body):
    return params_from_dicts([read_params_pkl(f, anny_sizes(body)) for f in files], body)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=4, help="train frames (one take)")
    ap.add_argument("--steps", type=int, default=140, help="training steps of each run")
    ap.add_argument("--points", type=int, default=1000, help="points per frame")
    ap.add_argument("--noise-deg", type=float, default=2.0, help="rotation noise std (deg)")
    ap.add_argument("--pose-lr", type=float, default=None, help="default: the preset's")
    ap.add_argument("--resolution", type=int, default=256, help="marching cubes")
    ap.add_argument("--samples", type=int, default=10_000, help="surface samples per mesh")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--keep", type=Path, help="keep subjects, runs and meshes here")
    ap.add_argument("--note", default="", help="free text stored in the JSON")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "pose_opt.json")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    timings: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        subjects = {}
        for name, noise in (("clean", 0.0), ("noisy", args.noise_deg)):
            t = time.perf_counter()
            cfg = SynthConfig(minimal=True, train_takes=1, test_takes=1, frames=args.frames,
                              test_frames=2, atlas_size=128, pose_noise_deg=noise)  # fmt: skip
            synthesize_subject(root / name, cfg, force=True)
            subjects[name] = root / name
            timings[f"synth_{name}_s"] = time.perf_counter() - t
        method = get_method("xavatar")
        overrides = {"train.steps": args.steps, "train.points_per_frame": args.points,
                     "train.rgb_start": args.steps, "train.val_points": 500,
                     "train.val_every": args.steps, "train.checkpoint_every": args.steps,
                     "train.color_points": 1, "train.pose_decay_steps": args.steps}  # fmt: skip
        runs = {"no_noise": ("clean", False), "no_pose_opt": ("noisy", False),
                "pose_opt": ("noisy", True)}  # fmt: skip
        summaries = {}
        for name, (subject, optimise) in runs.items():
            config = method.config("quick")
            set_fields(config, {**overrides, "train.optimize_poses": optimise})
            if optimise and args.pose_lr is not None:
                config.train.pose_lr = args.pose_lr
            t = time.perf_counter()
            summaries[name] = method.fit(subjects[subject], root / "runs" / name, config,
                                         force=True)  # fmt: skip
            timings[f"train_{name}_s"] = time.perf_counter() - t
            print(f"trained {name}: {method.describe(summaries[name])}")  # noqa: T201
        noisy_take = Subject.open(subjects["noisy"]).takes["train"][0]
        clean_take = Subject.open(subjects["clean"]).takes["train"][0]
        refined_dir = refined_take(root / "runs" / "pose_opt", noisy_take.name)
        motions = {"no_noise": clean_take.path, "no_pose_opt": noisy_take.path,
                   "pose_opt": refined_dir}  # fmt: skip
        preds = root / "pred"
        # the noisy registration meshes as predictions
        (preds / "noisy_input" / noisy_take.name).mkdir(parents=True, exist_ok=True)
        for k, f in enumerate(noisy_take.frames):
            shutil.copy(noisy_take.registration_ply(f),
                        preds / "noisy_input" / noisy_take.name / f"{k:04d}_def.ply")  # fmt: skip
        for name, motion in motions.items():
            t = time.perf_counter()
            animate(root / "runs" / name, motion, preds / name / noisy_take.name,
                    resolution=args.resolution, mode="track", force=True)  # fmt: skip
            timings[f"animate_{name}_s"] = time.perf_counter() - t
        means = {}
        for name in ROWS:
            t = time.perf_counter()
            r = evaluate(preds / name, subjects["clean"], "train", samples=args.samples)
            means[name] = {k: r["mean"][k] for k in KEYS}
            timings[f"evaluate_{name}_s"] = time.perf_counter() - t
        body = open_subject_body(Subject.open(subjects["noisy"]), None, None)
        truth = _params([noisy_take.path / TRUE_PARAMS_DIR / noisy_take.params_file(f).name
                         for f in noisy_take.frames], body)  # fmt: skip
        refined = _params([motions["pose_opt"] / "ANNY" / noisy_take.params_file(f).name
                           for f in noisy_take.frames], body)  # fmt: skip
        poses = {"noisy_input": pose_errors(body, read_take_params(noisy_take, body), truth),
                 "refined": pose_errors(body, refined, truth)}  # fmt: skip
    cd = {k: (means[k]["all/cd"], means[k]["hands/cd"]) for k in ROWS}
    checks = {
        "hands_cd_pose_opt_within_2x_no_noise": cd["pose_opt"][1] <= 2 * cd["no_noise"][1],
        "hands_cd_pose_opt_3x_better_than_no_pose_opt": 3 * cd["pose_opt"][1]
        <= cd["no_pose_opt"][1],
        "all_cd_pose_opt_better_than_no_pose_opt": cd["pose_opt"][0] < cd["no_pose_opt"][0],
        "all_cd_pose_opt_within_2x_no_noise": cd["pose_opt"][0] <= 2 * cd["no_noise"][0],
        "refined_joint_angles_closer_than_noisy": poses["refined"]["joint_angle_deg"]
        < poses["noisy_input"]["joint_angle_deg"],
        "refined_joint_positions_closer_than_noisy": poses["refined"]["joint_position_mm"]
        < poses["noisy_input"]["joint_position_mm"],
    }
    heads = ("CD All", "Hands", "Face", "MAX All", "Hands", "NC All", "Hands", "IoU All", "Hands")
    print(f"{'':46s} {' '.join(f'{h:>7s}' for h in heads)}")  # noqa: T201
    for k, label in ROWS.items():
        m = means[k]
        cells = [f"{m[k]:7.2f}" for k in ("all/cd", "hands/cd", "face/cd", "all/cd_max",
                                          "hands/cd_max")]  # fmt: skip
        cells += [f"{m[k]:7.3f}" for k in ("all/nc", "hands/nc", "all/iou_volume",
                                           "hands/iou_volume")]  # fmt: skip
        print(f"{label:46s} {' '.join(cells)}")  # noqa: T201
    for k, e in poses.items():
        print(f"poses {k}: joint angle {e['joint_angle_deg']:.2f}° (fingers "  # noqa: T201
              f"{e['hand_joint_angle_deg']:.2f}°), joint position {e['joint_position_mm']:.1f} mm "
              f"(hands {e['hand_joint_position_mm']:.1f} mm)")  # fmt: skip
    for k, v in checks.items():
        print(f"{k}: {'holds' if v else 'does NOT hold'}")  # noqa: T201
    report = {
        "rows": {ROWS[k]: means[k] for k in ROWS},
        "paper_cd_all_hands_mm": {ROWS[k]: v for k, v in PAPER.items()},
        "pose_errors": poses,
        "checks": checks,
        "settings": {
            "subject": f"synth --minimal, 1 train take × {args.frames} frames, seed 0",
            "pose_noise_deg": args.noise_deg,
            "preset": "quick",
            "overrides": overrides,
            "pose_lr": args.pose_lr or method.config("quick").train.pose_lr,
            "marching_cubes": args.resolution,
            "samples": args.samples,
            "threads": args.threads,
            "evaluation": "train split against the scans; part labels from the "
            "noise-free subject's registrations",
        },  # fmt: skip
        "pose_offsets": summaries["pose_opt"]["pose_offsets"],
        "timings_s": timings,
        "total_seconds": time.perf_counter() - start,
        "hardware": {
            "machine": platform.machine(),
            "processor": platform.processor(),
            "torch": torch.__version__,
        },  # fmt: skip
        "note": args.note,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1, default=str))


if __name__ == "__main__":
    main()
