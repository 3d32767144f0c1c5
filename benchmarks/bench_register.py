"""Registration accuracy and cost on synthetic subjects whose true registration is known.

    python benchmarks/bench_register.py [--frames 3] [--threads 2] [--subjects minimal,clothed]

Synthesises small subjects (``synth --minimal``; the clothed demo subject with a skirt; the
same with ``--noise-mm 2 --holes 5``), registers them with ``xavatar register``'s pipeline and
the real MediaPipe detector, and compares with the true Anny registrations synth wrote:

* per-vertex error (mm) over body, hands and face (issue 13 targets, minimal subject: ≤ 6 / 6 /
  4 mm);
* joint error (mm) over body joints and finger joints, and face-landmark error (the calibrated
  face landmarks on the true vs fitted body) (clothed targets: ≤ 25 / 15 / 8 mm; noisy ≤ 1.5×);
* seconds per frame split into render / detect / triangulate / fit (target ≤ 20 s on 2 cores).

The fit's fast poser is measured beside the faithful path (the backend's full forward pass,
shape blend shapes and all) in the same run: seconds per energy evaluation with gradients.
Writes benchmarks/results/register.json.
"""

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from xavatar.body.pose import params_from_rotations
from xavatar.data.params import read_take_params
from xavatar.data.subject_body import open_subject_body
from xavatar.data.synth.config import SynthConfig
from xavatar.data.synth.subject import synthesize_subject
from xavatar.data.xhumans import Subject
from xavatar.fitting.poser import Poser
from xavatar.register.calibrate import calibrate_landmarks
from xavatar.register.config import RegisterConfig
from xavatar.register.detect import LANDMARK_GROUPS, MediapipeDetector
from xavatar.register.pipeline import register_subject

SUBJECTS = {
    "minimal": {"minimal": True, "seed": 3, "phenotype": (0.3, 0.5, 0.6, 0.4, 0.7, 0.5)},
    "clothed": {"skirt": True, "seed": 0},
    "noisy": {"skirt": True, "seed": 0, "noise_mm": 2.0, "holes": 5},
}


def _errors(truth: Subject, mine: Subject, regressor) -> dict:
    body_t = open_subject_body(truth, None, None)
    body_m = open_subject_body(mine, None, None)
    labels = body_t.part_labels.numpy()
    names = body_t.bone_names
    finger = np.array([n.startswith(("finger", "metacarpal")) for n in names])
    vert = {k: [] for k in ("body", "face", "left_hand", "right_hand")}
    joint = {"body": [], "fingers": [], "face_landmarks": []}
    face_idx = LANDMARK_GROUPS["face"]
    for split in ("train", "test"):
        for take_t, take_m in zip(truth.all_takes(split), mine.all_takes(split), strict=True):
            pt, pm = read_take_params(take_t, body_t), read_take_params(take_m, body_m)
            with torch.no_grad():
                ot, om = body_t(pt), body_m(pm)
                lt = regressor(ot.vertices, ot.joints)[:, face_idx]
                lm = regressor(om.vertices, om.joints)[:, face_idx]
            dv = (ot.vertices - om.vertices).norm(dim=-1).numpy() * 1000
            dj = (ot.joints - om.joints).norm(dim=-1).numpy() * 1000
            for k, lab in (("body", 0), ("face", 1), ("left_hand", 2), ("right_hand", 3)):
                sel = labels == lab if lab != 1 else np.isin(labels, (1, 4))
                vert[k].append(dv[:, sel].mean(1))
            joint["body"].append(dj[:, ~finger].mean(1))
            joint["fingers"].append(dj[:, finger].mean(1))
            joint["face_landmarks"].append((lt - lm).norm(dim=-1).mean(1).numpy() * 1000)
    out = {f"vertex_{k}_mm": round(float(np.concatenate(v).mean()), 2) for k, v in vert.items()}
    out.update({f"joint_{k}_mm": round(float(np.concatenate(v).mean()), 2)
                for k, v in joint.items()})  # fmt: skip
    return out


def _poser_vs_reference(body, repeats: int = 5) -> dict:
    """Seconds per pose + backward: the fast poser vs the backend's forward (the reference)."""
    poser = Poser(body, shape_step=0.05 if body.name == "anny" else 1.0)
    rot = torch.zeros(1, body.num_bones, 3, requires_grad=True)
    transl = torch.zeros(1, 3)

    def fast():
        v, _ = poser(rot, transl, None, torch.zeros(body.n_shape, requires_grad=True))
        v.sum().backward()

    def reference():
        p = params_from_rotations(body, rot, transl)
        p.shape = body.subject_shape.clone().requires_grad_(True)
        body(p, validate=False).vertices.sum().backward()

    times = {}
    for name, fn in (("poser", fast), ("reference", reference)):
        fn()
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        times[name] = (time.perf_counter() - start) / repeats
    return {"seconds_poser": round(times["poser"], 4),
            "seconds_reference": round(times["reference"], 4),
            "ratio": round(times["reference"] / times["poser"], 2)}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3, help="frames per take (1 train + 1 test)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--subjects", default="minimal,clothed,noisy")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/register.json"))
    ap.add_argument("--note", default="")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    detector = MediapipeDetector()
    results = {"machine": platform.processor() or platform.machine(), "threads": args.threads,
               "frames_per_take": args.frames, "note": args.note, "subjects": {}}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.subjects.split(","):
            src, dst = Path(tmp) / name, Path(tmp) / f"{name}_registered"
            cfg = SynthConfig(train_takes=1, test_takes=1, frames=args.frames,
                              test_frames=args.frames, **SUBJECTS[name])  # fmt: skip
            synthesize_subject(src, cfg)
            truth = Subject.open(src)
            start = time.perf_counter()
            report = register_subject(src, dst, detector=detector)
            seconds = time.perf_counter() - start
            mine = Subject.open(dst)
            regressor, _ = calibrate_landmarks(open_subject_body(mine, None, None), detector)
            row = _errors(truth, mine, regressor)
            frames = report["frames"]
            split = {k: round(float(np.mean([f[k] for f in frames])), 2)
                     for k in ("seconds_render", "seconds_detect", "seconds_triangulate",
                               "seconds_fit", "seconds")}  # fmt: skip
            row.update({
                "frames": len(frames), "seconds_total": round(seconds, 1),
                "seconds_shape": report["shape"]["seconds"], "per_frame": split,
                "shape_true": [round(float(s), 3) for s in truth.shape],
                "shape_estimated": report["shape"]["shape"],
            })  # fmt: skip
            results["subjects"][name] = row
            print(name, json.dumps(row))  # noqa: T201
            trimesh.util.log.setLevel("ERROR")
        body = open_subject_body(Subject.open(Path(tmp) / f"{name}_registered"), None, None)
        results["poser_vs_reference"] = _poser_vs_reference(body)
        print("poser vs reference", results["poser_vs_reference"])  # noqa: T201
    results["config"] = RegisterConfig().__dict__
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print("written", args.out)  # noqa: T201


if __name__ == "__main__":
    main()
