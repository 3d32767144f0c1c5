"""What do our own registrations cost an avatar?  (issue 13: within 15 % of the true ones)

    python benchmarks/bench_register_train.py [--out DIR] [--threads 2]
                                              [--clothing-sigma-cm S] [--name register_train]
                                              [--reuse] [--set train.KEY=VALUE ...]

The quick demo's subject (skirt) is registered whole by ``xavatar register``'s pipeline with
the real MediaPipe detector and ``--shape-from`` a minimally clothed take of the same person
(``synth --minimal``, same phenotype and seed); the true ``ANNY/`` folders and body file are
not read.  X-Avatar is then trained twice with the quick demo's settings — on the true
registrations and on ours — animated with the matching registrations of the test scans
(true ones / ours) and evaluated against the true test scans with the demo's metrics.

Writes benchmarks/results/register_train.json: the registration's errors against the truth
(as bench_register) and its test meshes' own CD against the test scans (true and ours),
its cost, and both avatars' metrics with the relative change.  About 45 minutes on 2
cores.
"""

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from xavatar.animate.animator import animate
from xavatar.data.subject_body import open_subject_body
from xavatar.data.synth.subject import synthesize_subject
from xavatar.data.xhumans import Subject
from xavatar.demo import demo_settings, method_config
from xavatar.errors import XAvatarError
from xavatar.eval.evaluate import evaluate
from xavatar.methods import get_method, parse_field, set_fields
from xavatar.register.calibrate import calibrate_landmarks
from xavatar.register.config import RegisterConfig
from xavatar.register.detect import MediapipeDetector
from xavatar.register.pipeline import register_subject

sys.path.insert(0, str(Path(__file__).parent))
from bench_register import _errors  # noqa: E402

KEYS = ("all/cd", "hands/cd", "face/cd", "all/cd_max", "all/nc", "all/psnr")


def _avatar(subject: Path, motion_root: Path, gt: Path, root: Path, settings) -> dict:
    """Train X-Avatar on ``subject``, animate the test takes of ``motion_root``, evaluate."""
    method = get_method("xavatar")
    start = time.perf_counter()
    method.fit(subject, root / "run", method_config(method, settings))
    trained = time.perf_counter() - start
    for take in Subject.open(motion_root).all_takes("test"):
        animate(root / "run", take.path, root / "pred" / take.name,
                resolution=settings.resolution)  # fmt: skip
    r = evaluate(root / "pred", gt, "test", root / "metrics.json", samples=settings.samples,
                 views=settings.views, image_size=settings.image_size)  # fmt: skip
    return {**{k: round(float(r["mean"][k]), 4) for k in KEYS},
            "train_seconds": round(trained, 1)}  # fmt: skip


def _registration_cd(subject: Path, gt: Path, root: Path, settings) -> dict:
    """The test registrations' own meshes as the prediction, against the true test scans: the
    floor an avatar animated with them sits on (Hands and Face are body-model parts of the
    scan, so the true registrations score 0 there up to the face region's border)."""
    pred = root / "registration_pred"
    for take in Subject.open(subject).all_takes("test"):
        (pred / take.name).mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(take.frames):
            shutil.copyfile(take.registration_ply(f), pred / take.name / f"{i:04d}_def.ply")
    r = evaluate(pred, gt, "test", root / "registration_metrics.json",
                 samples=settings.samples, views=0)  # fmt: skip
    return {k: round(float(r["mean"][k]), 4) for k in KEYS if not k.endswith("psnr")}


def _override(text: str) -> tuple[str, object]:
    """``train.KEY=VALUE`` → (KEY, VALUE parsed as JSON where it parses, else the string)."""
    if "=" not in text or not text.startswith("train."):
        sys.exit(f"--set {text!r}: expected train.KEY=VALUE")
    return parse_field(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="keep the subjects and runs here")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--results", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--clothing-sigma-cm", type=float, help="RegisterConfig.clothing_sigma_cm")
    ap.add_argument("--name", default="register_train", help="results file name (no .json)")
    ap.add_argument("--reuse", action="store_true",
                    help="take the subjects and registrations kept in --out by an earlier run")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a training override in both arms, e.g. train.prior_scan_frames=12")
    args = ap.parse_args()
    if args.reuse and args.out is None:
        ap.error("--reuse needs --out (the folder an earlier run kept)")
    if args.reuse and args.clothing_sigma_cm is not None:
        ap.error("--clothing-sigma-cm changes the registration, which --reuse does not redo")
    config = RegisterConfig()
    if args.clothing_sigma_cm is not None:
        config.clothing_sigma_cm = args.clothing_sigma_cm
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    settings = demo_settings(quick=True)
    overrides = dict(_override(kv) for kv in args.set)
    try:  # method_config drops names a method lacks; a misspelt --set must not pass silently
        set_fields(method_config(get_method("xavatar"), settings), overrides)
    except XAvatarError as e:
        ap.error(f"--set: {e}")
    settings = replace(settings, overrides={**settings.overrides, **overrides})
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        subject, minimal, reg = root / "subject", root / "minimal", root / "registered"
        detector = MediapipeDetector()
        if args.reuse:
            if not (reg / "register_report.json").is_file():
                sys.exit(f"--reuse: no registration kept in {root} (run once without --reuse)")
            report = json.loads((reg / "register_report.json").read_text())
            seconds = report["seconds"]
            for made in ("cd_true", "cd_ours", "true_reg", "our_reg"):  # the earlier run's
                shutil.rmtree(root / made, ignore_errors=True)
        else:
            synthesize_subject(subject, settings.synth)
            bare = replace(settings.synth, skirt=False, minimal=True, frames=2, test_frames=2,
                           train_takes=1, test_takes=1)  # fmt: skip
            synthesize_subject(minimal, bare)
            start = time.perf_counter()
            report = register_subject(subject, reg, shape_from=minimal, detector=detector,
                                      config=config, force=True)  # fmt: skip
            seconds = time.perf_counter() - start
        truth, mine = Subject.open(subject), Subject.open(reg)
        regressor, _ = calibrate_landmarks(open_subject_body(mine, None, None), detector)
        registration = {
            "frames": len(report["frames"]),
            "shape_true": [round(float(s), 3) for s in truth.shape],
            "shape_estimated": report["shape"]["shape"],
            "seconds_shape": report["shape"]["seconds"],
            "seconds_per_frame": report["seconds_per_frame"],
            "seconds_total": round(seconds, 1),
            "errors": _errors(truth, mine, regressor),
        }
        registration["mesh_cd_true"] = _registration_cd(subject, subject, root / "cd_true",
                                                        settings)  # fmt: skip
        registration["mesh_cd_ours"] = _registration_cd(reg, subject, root / "cd_ours", settings)
        print("registration", json.dumps(registration))  # noqa: T201
        true_arm = _avatar(subject, subject, subject, root / "true_reg", settings)
        print("true registrations", json.dumps(true_arm))  # noqa: T201
        our_arm = _avatar(reg, reg, subject, root / "our_reg", settings)
        print("our registrations", json.dumps(our_arm))  # noqa: T201
    change = {k: round(our_arm[k] / true_arm[k] - 1.0, 4) for k in ("all/cd", "hands/cd",
                                                                    "face/cd")}  # fmt: skip
    out = {
        "note": "the quick demo's subject registered with --shape-from a minimal take of the "
                "same person; X-Avatar trained with the quick demo's settings on the true "
                "registrations and on ours, animated with the matching test registrations, "
                "evaluated against the true test scans; 2 threads",
        "registration": registration, "register_config": report["config"],
        "reused_registration": args.reuse, "training_overrides": overrides,
        "avatar_true_registrations": true_arm, "avatar_our_registrations": our_arm,
        "relative_change": change, "within_15_percent": all(v <= 0.15 for v in change.values()),
    }  # fmt: skip
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / f"{args.name}.json").write_text(json.dumps(out, indent=1))
    print("change", change)  # noqa: T201


if __name__ == "__main__":
    main()
