"""How noisy the part box IoUs are, and what a perfect mesh scores on them.

The official hand and face IoUs are box IoUs of the part's surface samples (~200 of the 10k
for the face), so one draw of samples moves them.  For a subject's test scans this measures,
with :func:`xavatar.eval.metrics.part_bbox_ious`:

* the ceiling: each scan against itself (two independent draws), the score of a perfect mesh;
* the spread (std over ``--seeds`` seeds) of the 12-frame mean of one draw (the official
  evaluator) and of ``BBOX_DRAWS`` draws (ours) — for the scans against themselves and, with
  ``--pred DIR`` (an animate output folder, one sub-folder per test take), for a prediction;
* with ``--pred``, where prediction and scan disagree inside the face volume IoU's region
  (cm³ per frame, by the label of the nearest registration vertex).

    python benchmarks/bench_metric_noise.py [--demo quick|default] [--pred DIR] [--seeds 8]
        [--subject DIR]

Writes benchmarks/results/metric_noise.json.  About a minute on 2 cores, 1.5 with ``--pred``
(plus the subject's synthesis, ~15 s, without ``--subject``).  The spreads are standard
deviations over ``--seeds`` seeds, themselves noisy at 8.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    import trimesh
    from scipy.spatial import cKDTree

    from xavatar.body.parts import PartLabel
    from xavatar.data.subject_body import open_subject_body
    from xavatar.data.synth.subject import synthesize_subject
    from xavatar.data.xhumans import Subject, read_scan_pkl
    from xavatar.demo import DEMO_PRESETS
    from xavatar.errors import XAvatarError
    from xavatar.eval.evaluate import pred_files, registration_vertices
    from xavatar.eval.metrics import BBOX_DRAWS, FACE_LABELS, part_bbox_ious, region_box

    ap = argparse.ArgumentParser()
    ap.add_argument("--demo", choices=list(DEMO_PRESETS), default="default")
    ap.add_argument("--subject", type=Path, help="a synthesised subject (default: synthesise)")
    ap.add_argument("--pred", type=Path, help="animated meshes of the test takes")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--results", type=Path, default=RESULTS)
    args = ap.parse_args()
    if args.seeds < 2:
        ap.error("--seeds must be ≥ 2 (the spread is a standard deviation over seeds)")
    if args.pred and not args.pred.is_dir():
        ap.error(f"--pred {args.pred} is not a folder")
    settings = DEMO_PRESETS[args.demo]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.subject
        if root is None:
            root = Path(tmp) / "subject"
            synthesize_subject(root, settings.synth)
        subject = Subject.open(root)
        body = open_subject_body(subject, None, None)
        labels = body.part_labels.numpy()
        takes = subject.all_takes("test")
        try:
            preds = pred_files(args.pred, takes) if args.pred else {}
        except XAvatarError as e:
            ap.error(f"--pred: {e}")
        frames = []  # (gt mesh, registration tree, pred mesh or None)
        for take in takes:
            for i, frame in enumerate(take.frames):
                scan = read_scan_pkl(take.mesh_file(frame))
                reg = registration_vertices(take, frame, body)
                pred = trimesh.load(preds[take.name][i], process=False) if preds else None
                frames.append((trimesh.Trimesh(scan.vertices, scan.faces), cKDTree(reg), pred))
        groups = {"face": [FACE_LABELS],
                  "hands": [(PartLabel.LEFT_HAND,), (PartLabel.RIGHT_HAND,)]}  # fmt: skip
        out = {"demo": args.demo, "frames": len(frames), "samples": settings.samples,
               "seeds": args.seeds, "bbox_draws": BBOX_DRAWS}  # fmt: skip
        for who in ["scan_vs_itself"] + (["pred"] if args.pred else []):
            for draws in (1, BBOX_DRAWS):
                means = {part: [] for part in groups}  # per part, one 12-frame mean per seed
                for s in range(args.seeds):
                    values = {part: [] for part in groups}
                    for f, (gt, tree, pred) in enumerate(frames):
                        # against itself, a scan's two draws still take two seeds
                        a = gt if who == "scan_vs_itself" else pred
                        boxes = part_bbox_ious(a, gt, tree, labels, groups, settings.samples,
                                               1000 * s + 17 * f, draws)  # fmt: skip
                        for part in groups:
                            values[part].append(boxes[part])
                    for part in groups:
                        means[part].append(float(np.mean(values[part])))
                for part in groups:
                    key = f"{who}/{part}/draws{draws}"
                    spread = float(np.std(means[part]))
                    out[key] = {"mean": round(float(np.mean(means[part])), 4),
                                "std_of_frame_mean": round(spread, 4)}  # fmt: skip
                    print(key, out[key])
        if args.pred:  # where prediction and scan disagree in the face IoU's region
            volumes: dict[str, float] = {}
            for f, (gt, tree, pred) in enumerate(frames):
                lo, hi = region_box(tree.data[np.isin(labels, FACE_LABELS)])  # volume_iou's
                pts = np.random.default_rng(f).uniform(lo, hi, (50_000, 3))
                a, b = pred.ray.contains_points(pts), gt.ray.contains_points(pts)
                cm3 = float(np.prod(hi - lo)) * 1e6 / len(pts) / len(frames)
                near = labels[tree.query(pts)[1]]
                for name, mask in (("pred_only", a & ~b), ("scan_only", ~a & b)):
                    for label in np.unique(near[mask]):
                        key = f"{name}/{PartLabel(label).name.lower()}"
                        volumes[key] = volumes.get(key, 0.0) + (mask & (near == label)).sum() * cm3
            out["face_region_disagreement_cm3_per_frame"] = {
                k: round(v, 2) for k, v in sorted(volumes.items())}  # fmt: skip
            print(out["face_region_disagreement_cm3_per_frame"])
    out["seconds"] = round(time.perf_counter() - t0, 1)
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "metric_noise.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
