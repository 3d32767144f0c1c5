"""Motion import cost per frame: BVH rotation transfer and joint-position fitting (IK).

    python benchmarks/bench_motion.py [--frames 120] [--threads 2]

Both are measured beside their faithful slow reference in the same run: the transfer against
``retarget(..., reference=True)`` (every frame and bone one at a time in numpy), the fit
against the same optimisation with the per-joint forward-kinematics loop instead of the
level-batched one.  Prints seconds per frame and the ratios; writes
benchmarks/results/motion.json.  Targets (issue 14): ≤ 0.05 s/frame transfer, ≤ 0.5 s/frame fit.
"""

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from xavatar.body import create_body_model
from xavatar.motion.bvh import write_bvh
from xavatar.motion.fit import fit_joints
from xavatar.motion.importer import bvh_source
from xavatar.motion.kinematics import (
    forward_kinematics,
    forward_kinematics_loop,
    rest_joints,
    to_matrix,
)
from xavatar.motion.retarget import retarget
from xavatar.motion.skeletons import FAMILIES, TARGET_BONES

MIXAMO = FAMILIES["mixamo"]


def mixamo_bvh(body, frames: int, path: Path) -> None:
    """A Mixamo-named BVH (cm) of a smooth random motion on the bones Mixamo has."""
    anny = {s: b[0] for s, b in TARGET_BONES["anny"].items()}
    names = [n for n, s in MIXAMO.items() if s in anny and s != "neck_upper"]
    bones = [body.bone_names.index(anny[MIXAMO[n]]) for n in names]
    parents = []
    for b in bones:  # nearest ancestor that is in the file
        p = body.parents[b]
        while p >= 0 and p not in bones:
            p = body.parents[p]
        parents.append(bones.index(p) if p >= 0 else -1)
    order = sorted(range(len(names)), key=lambda k: bones[k])  # parents first
    names = [names[k] for k in order]
    bones = [bones[k] for k in order]
    parents = [order.index(parents[k]) if parents[k] >= 0 else -1 for k in order]
    rest = rest_joints(body).numpy()[bones]
    t = np.arange(frames) / 30
    gen = np.random.default_rng(0)
    aa = 0.3 * np.sin(t[:, None, None] * gen.uniform(1, 6, (1, len(names), 3)))
    rot = to_matrix(torch.from_numpy(aa)).numpy()
    root = rest[0] + np.stack([0 * t, 0 * t, 0.8 * t], 1)
    write_bvh(path, names, parents, rest, rot, root, 30.0)


def timed(fn) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--fit-frames", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "motion.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    body = create_body_model("anny")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "m.bvh"
        mixamo_bvh(body, args.frames, path)
        retarget(bvh_source(path, 30.0), body)  # warm-up
        fast_s, (fast, _) = timed(lambda: retarget(bvh_source(path, 30.0), body))
        slow_s, (slow, _) = timed(lambda: retarget(bvh_source(path, 30.0), body, reference=True))
    with torch.no_grad():
        agree = float((body(fast).joints - body(slow).joints).abs().max())
    # joint fit: the joints of the transferred motion, under Anny's own bone names
    n = args.fit_frames
    bones = [body.bone_names.index(b[0]) for s, b in TARGET_BONES["anny"].items()
             if s not in ("lower_back", "neck_upper", "jaw") and "eye" not in s]  # fmt: skip
    with torch.no_grad():
        target = body(fast[:n]).joints[:, bones]
    finger = ["finger" in body.bone_names[b] for b in bones]
    fit_s, (_, fit_report) = timed(lambda: fit_joints(target, bones, finger, body))
    ref_s, _ = timed(lambda: fit_joints(target, bones, finger, body, fk=forward_kinematics_loop))
    result = {
        "machine": f"{platform.machine()}, {args.threads} threads",
        "torch": torch.__version__,
        "bvh_transfer": {
            "frames": fast.batch_size, "seconds_per_frame": fast_s / fast.batch_size,
            "reference_seconds_per_frame": slow_s / fast.batch_size,
            "speedup_vs_reference": slow_s / fast_s, "max_joint_difference_m": agree,
            "target_seconds_per_frame": 0.05,
        },
        "joint_fit": {
            "frames": n, "seconds_per_frame": fit_s / n, "reference_seconds_per_frame": ref_s / n,
            "speedup_vs_reference": ref_s / fit_s,
            "mean_joint_error_mm": fit_report["mean_joint_error_mm"],
            "target_seconds_per_frame": 0.5, "fk": forward_kinematics.__name__,
        },
    }  # fmt: skip
    print(json.dumps(result, indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
