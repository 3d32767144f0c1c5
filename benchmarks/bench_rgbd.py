"""RGB-D training (seed §2.6, Tab. 9) against scan training on the quick demo's subject.

Rows, all evaluated on the **full test scans** of the same subject (unseen poses, hand gestures
and expressions), each trained with the quick RGB-D demo's preset and step count:

* ``scan``         — X-Avatar trained on the scans (the reference of issue 15's 1.5× criterion);
* ``rgbd``         — X-Avatar trained on one RGB-D view per frame (``--mode rgbd``);
* ``rgbd_noisy``   — the same on the subject re-synthesised with ``--depth-noise-mm`` (scans,
  colour images and poses byte-identical; only the depth differs);
* ``pina``         — PINA (SNARF in RGB-D mode) on the noise-free renders (``--pina``).

Writes benchmarks/results/rgbd.json with the means, the ratios rgbd/scan and noisy/noise-free,
and the timings.

    python benchmarks/bench_rgbd.py [--rows scan,rgbd,rgbd_noisy] [--noise-mm 3] [--steps N]
        [--threads T] [--seed N] [--keep DIR] [--note TEXT]
"""

import argparse
import json
import logging
import platform
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from xavatar.animate.animator import animate
from xavatar.data.synth.subject import synthesize_subject
from xavatar.data.xhumans import Subject
from xavatar.demo import demo_settings, method_config
from xavatar.eval.evaluate import evaluate
from xavatar.methods import get_method

KEYS = ("all/cd", "hands/cd", "face/cd", "all/cd_max", "all/nc", "hands/nc", "face/nc")


def run_row(name, subject_dir, work, settings, method_name, mode, seed=0):
    method = get_method(method_name)
    config = method_config(method, settings, mode)
    t0 = time.perf_counter()
    options = {"mode": mode, "seed": seed} if mode != "scan" else {"seed": seed}
    summary = method.fit(subject_dir, work / "runs" / name, config, **options)
    train_s = time.perf_counter() - t0
    subject = Subject.open(subject_dir)
    t0 = time.perf_counter()
    for take in subject.all_takes("test"):
        animate(work / "runs" / name, take.path, work / "pred" / name / take.name,
                resolution=settings.resolution)  # fmt: skip
    anim_s = time.perf_counter() - t0
    r = evaluate(work / "pred" / name, subject_dir, "test", work / "metrics" / f"{name}.json",
                 samples=settings.samples)  # fmt: skip
    return {"method": method.display_name if mode == "scan" else method.rgbd_display_name,
            "mode": mode, "means": {k: r["mean"][k] for k in KEYS},
            "train_seconds": train_s, "train_s_per_it": summary["s_per_it"],
            "val_surface_mm": summary.get("val_surface_mm"),
            "val_accuracy": summary.get("val_accuracy"), "animate_seconds": anim_s}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", default="scan,rgbd,rgbd_noisy")
    ap.add_argument("--pina", action="store_true", help="also the PINA row")
    ap.add_argument("--noise-mm", type=float, default=3.0)
    ap.add_argument("--steps", type=int, default=None, help="default: the quick demo's")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--seed", type=int, default=0, help="training seed (results: rgbd.json "
                    "for 0, rgbd_seed<N>.json otherwise)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the work folder here")
    ap.add_argument("--note", default="")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    settings = demo_settings(quick=True, rgbd=True)
    if args.steps:
        settings = replace(settings, steps=args.steps)
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench_rgbd_"))
    work.mkdir(parents=True, exist_ok=True)
    rows = args.rows.split(",") + (["pina"] if args.pina else [])
    subjects = {"clean": work / "subject", "noisy": work / "subject_noisy"}
    if not subjects["clean"].exists():
        synthesize_subject(subjects["clean"], settings.synth)
    if "rgbd_noisy" in rows and not subjects["noisy"].exists():
        synthesize_subject(subjects["noisy"], replace(settings.synth, depth_noise_mm=args.noise_mm))
    plan = {
        "scan": ("xavatar", "scan", "clean"), "rgbd": ("xavatar", "rgbd", "clean"),
        "rgbd_noisy": ("xavatar", "rgbd", "noisy"), "pina": ("snarf", "rgbd", "clean"),
    }  # fmt: skip
    results = {}
    for name in rows:
        method_name, mode, which = plan[name]
        # a scan row trains with the scan demo's point count (the RGB-D presets have their own)
        row_settings = demo_settings(quick=True, rgbd=False) if mode == "scan" else settings
        row_settings = replace(row_settings, steps=settings.steps)
        results[name] = run_row(name, subjects[which], work, row_settings, method_name, mode,
                                args.seed)
        print(name, json.dumps(results[name]["means"]))  # noqa: T201
    ratios = {}
    if "scan" in results and "rgbd" in results:
        ratios["rgbd_over_scan"] = {k: results["rgbd"]["means"][k] / results["scan"]["means"][k]
                                    for k in ("all/cd", "hands/cd", "face/cd")}  # fmt: skip
    if "rgbd" in results and "rgbd_noisy" in results:
        ratios["noisy_over_clean"] = {
            k: results["rgbd_noisy"]["means"][k] / results["rgbd"]["means"][k]
            for k in ("all/cd", "hands/cd", "face/cd")
        }
    out = {
        "note": args.note, "seed": args.seed, "noise_mm": args.noise_mm, "steps": settings.steps,
        "resolution": settings.resolution, "threads": args.threads,
        "cpu": platform.processor() or platform.machine(), "rows": results, "ratios": ratios,
    }  # fmt: skip
    name = "rgbd.json" if args.seed == 0 else f"rgbd_seed{args.seed}.json"
    path = Path(__file__).parent / "results" / name
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(ratios, indent=1))  # noqa: T201
    print(f"written to {path}")  # noqa: T201
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
