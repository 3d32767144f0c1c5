"""Training cost: part-aware vs all-bone ("full") initialisation, and the quick preset's fast
path vs its reference path, measured in the same run.

    python benchmarks/bench_train.py [--steps 100] [--paper] [--throughput STEPS] [--subject S]

Measures, on a synthetic subject: correspondence-search time and full training-step time with
part-aware init (each point starts from its part's bone group) vs the all-bone set (every point
starts from "full"), for the quick preset (and the paper preset with --paper, on fewer points);
then a quick-preset training run: wall time, held-out occupancy accuracy per validation, peak
memory.  The paper reports 1.29 vs 3.85 s/it (≈3×) on a GPU.

``--throughput STEPS`` (issue 12): the quick preset at the quick demo's sizes trained STEPS steps
on the reference path (every point searches from its part's init bones; eight-corner voxel
lookups; a voxel pre-blend per search) and on the fast one (registration starts, fused
``grid_sample`` lookups, one pre-blend per step), then the
fast one again for the reference's wall time; s/it, points/s and held-out occupancy accuracy
of each (the same held-out points).  ``--subject`` reuses a subject folder (default: the quick
demo's subject, synthesised).  Writes benchmarks/results/train.json (throughput:
train_throughput.json).
"""

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from xavatar.data.subject_body import open_subject_body
from xavatar.data.synth.config import SynthConfig
from xavatar.data.synth.subject import synthesize_subject
from xavatar.data.xhumans import Subject
from xavatar.methods import get_method, set_fields
from xavatar.model.avatar import XAvatar
from xavatar.model.skinning import VoxelGrids, VoxelSkinningField
from xavatar.train import losses as L
from xavatar.train.data import load_frames, sample_batch
from xavatar.train.init import initialise
from xavatar.train.trainer import TrainStep


def step_times(preset_name: str, subject: Subject, points: int, repeats: int = 3) -> dict:
    preset = get_method("xavatar").config(preset_name)
    preset.train.points_per_frame = points
    body = open_subject_body(subject, None, None)
    avatar = XAvatar(preset.model, body)
    initialise(avatar, body, min(preset.train.init_steps, 50))
    frames = load_frames(subject, "train", body)[:2]
    rng = np.random.default_rng(0)
    c = preset.train
    batch = sample_batch(frames, points, c.sigma, rng, True, c.normal_points, c.color_points)
    cond = torch.stack([f.cond for f in frames])
    tfs = torch.stack([f.tfs for f in frames])
    step = TrainStep(avatar, L.BodyPriors(body), preset.train)
    out = {}
    part_labels = batch.labels
    for mode, labels in (("part_aware", part_labels), ("all_bones", None)):
        search, full = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            avatar.query(batch.points, cond, tfs, labels)
            search.append(time.perf_counter() - t)
            batch.labels = labels
            t = time.perf_counter()
            terms = step(batch, cond, tfs, 10_000)
            terms["total"].backward()
            full.append(time.perf_counter() - t)
        out[mode] = {"search_s": float(np.median(search)), "s_per_it": float(np.median(full))}
    out["search_ratio"] = out["all_bones"]["search_s"] / out["part_aware"]["search_s"]
    out["step_ratio"] = out["all_bones"]["s_per_it"] / out["part_aware"]["s_per_it"]
    return out


def _quick_run(subject: Path, out: Path, steps: int, fast: bool) -> dict:
    """The quick preset at the quick demo's sizes, ``steps`` steps on the fast or the
    reference path; wall time, s/it, points/s, final held-out accuracy."""
    from xavatar.demo import demo_settings

    method = get_method("xavatar")
    config = method.config("quick")
    set_fields(config, {**demo_settings(quick=True).overrides, "train.val_every": steps,
                        "train.registration_starts": fast})  # fmt: skip
    VoxelGrids.fused = VoxelSkinningField.reuse_blend = fast
    try:
        start = time.perf_counter()
        run = method.fit(subject, out, config, max_steps=steps)
        wall = time.perf_counter() - start
    finally:
        VoxelGrids.fused = VoxelSkinningField.reuse_blend = True
    points = config.train.points_per_frame * config.train.frames_per_batch
    return {"steps": steps, "wall_s": wall, "s_per_it": run["s_per_it"],
            "points_per_s": points / run["s_per_it"],
            "val_accuracy": run["val_accuracy"]}  # fmt: skip


def throughput(args, tmp: Path) -> dict:
    if args.subject is not None:
        subject = args.subject
    else:
        from xavatar.demo import demo_settings

        subject = tmp / "demo-subject"
        synthesize_subject(subject, demo_settings(quick=True).synth)
    ref = _quick_run(subject, tmp / "reference", args.throughput, fast=False)
    fast = _quick_run(subject, tmp / "fast", args.throughput, fast=True)
    equal = max(1, round(args.throughput * ref["wall_s"] / fast["wall_s"]))
    fast_equal = _quick_run(subject, tmp / "fast-equal-wall", equal, fast=True)
    report = {"torch": torch.__version__, "threads": torch.get_num_threads(),
              "subject": str(subject), "reference": ref, "fast": fast,
              "fast_equal_wall": fast_equal,
              "throughput_ratio": fast["points_per_s"] / ref["points_per_s"],
              "note": "same machine, same run; reference = part-aware init sets, "
                      "eight-corner voxel lookups and a voxel pre-blend per search, fast = "
                      "registration starts, grid_sample lookups and one pre-blend per step "
                      "(both with the one-gather corner sum, voxel weights once per step, "
                      "fused Adam)"}  # fmt: skip
    for name in ("reference", "fast", "fast_equal_wall"):
        r = report[name]
        print(f"{name:16s} {r['steps']:4d} steps {r['wall_s']:6.0f} s  {r['s_per_it']:.2f} s/it  "
              f"{r['points_per_s']:6.0f} pts/s  held-out accuracy {r['val_accuracy']:.4f}")
    print(f"throughput ratio fast / reference: {report['throughput_ratio']:.2f}x")
    return report


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--paper", action="store_true", help="also time the paper preset")
    ap.add_argument("--throughput", type=int, default=0, metavar="STEPS",
                    help="only the fast-vs-reference training comparison, STEPS steps")
    ap.add_argument("--subject", type=Path, default=None, help="subject of --throughput")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "train.json")
    args = ap.parse_args()
    torch.set_num_threads(2)
    if args.throughput:
        with tempfile.TemporaryDirectory() as tmp:
            report = throughput(args, Path(tmp))
        report["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        out = args.out.with_name("train_throughput.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=1))
        return
    report = {"torch": torch.__version__, "threads": torch.get_num_threads()}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "subject"
        synthesize_subject(root, SynthConfig(train_takes=3, test_takes=1, frames=12, test_frames=8))
        subject = Subject.open(root)
        report["quick"] = step_times("quick", subject, 1500)
        q = report["quick"]
        print(f"quick  search part-aware {q['part_aware']['search_s']:.2f} s · all bones "
              f"{q['all_bones']['search_s']:.2f} s ({q['search_ratio']:.2f}x) · step "
              f"{q['part_aware']['s_per_it']:.2f} vs {q['all_bones']['s_per_it']:.2f} s/it "
              f"({q['step_ratio']:.2f}x)")  # fmt: skip
        if args.paper:
            report["paper"] = step_times("paper", subject, 1000, repeats=1)
            p = report["paper"]
            print(f"paper  (1000 pts/frame) step {p['part_aware']['s_per_it']:.2f} vs "
                  f"{p['all_bones']['s_per_it']:.2f} s/it ({p['step_ratio']:.2f}x)")  # fmt: skip
        start = time.perf_counter()
        config = get_method("xavatar").config("quick")
        set_fields(config, {"train.val_every": max(args.steps // 4, 1)})
        run = get_method("xavatar").fit(root, Path(tmp) / "run", config, max_steps=args.steps)
        wall = time.perf_counter() - start
        val = (Path(tmp) / "run" / "val.csv").read_text().strip().splitlines()[1:]
        accuracy = [tuple(map(float, r.split(","))) for r in val]
        report["quick_run"] = {"steps": args.steps, "wall_s": wall, "s_per_it": run["s_per_it"],
                               "val_accuracy": accuracy}  # fmt: skip
    report["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"quick run: {args.steps} steps in {wall:.0f} s ({run['s_per_it']:.2f} s/it); "
          f"held-out accuracy {accuracy}; peak RSS {report['peak_rss_mb']:.0f} MB")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
