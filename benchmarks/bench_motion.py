"""Motion import cost per frame and joint-fit accuracy: BVH rotation transfer, AMASS transfer
onto Anny (template skeleton + floor step), joint-position fitting (IK with the fitting
library's stages).

    OMP_NUM_THREADS=1 python benchmarks/bench_motion.py [--frames 120] [--fit-frames 150]

The BVH transfer is measured beside its faithful slow reference in the same run
(``retarget(..., reference=True)``: every frame and bone one at a time in numpy).  The joint fit
is run on the joints of a known Anny motion (the transferred BVH), without noise and with 1 cm
of Gaussian noise per coordinate: mean joint error against the truth (body, fingers) and the
jerk (mean |third difference|, mm/frame³) of the input, the output and the truth.  One thread
by default (the targets are for 2 cores).  Writes benchmarks/results/motion.json.  Targets
(issue 14): ≤ 0.05 s/frame transfer, ≤ 0.5 s/frame fit.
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
from xavatar.fitting.poser import Poser
from xavatar.motion.bvh import write_bvh
from xavatar.motion.fit import fit_joints, jerk
from xavatar.motion.importer import bvh_source, motion_params
from xavatar.motion.kinematics import rest_joints, to_matrix
from xavatar.motion.retarget import retarget
from xavatar.motion.skeletons import FAMILIES, TARGET_BONES

MIXAMO = FAMILIES["mixamo"]
NOTE = (
    "1 thread (torch.set_num_threads(1), OMP_NUM_THREADS=1) on a 2-core machine shared with "
    "training jobs (load average 2-4): timings are upper bounds. The joint fit is "
    "xavatar.fitting's Fitter with motion.fit.IK_STAGES. The Adam IK it replaced, measured on "
    "the same machine with 1 thread on the test motion (tests/motion/helpers.smooth_anny_motion, "
    "60 frames, 55 SMPL-X-named joints): 0.13 s/frame; no noise body 2.64 / fingers 7.28 mm; "
    "1 cm noise 9.26 / 10.85 mm, output jerk 18.9 (input 71.6, truth 9.8) mm/frame^3. The "
    "Fitter on the same motion: 0.08 s/frame; 0.86 / 0.79 mm; 5.89 / 6.64 mm, jerk 10.3."
)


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


def amass_npz(frames: int, path: Path) -> None:
    """An AMASS-style SMPL-X npz (Z up) of a smooth random motion."""
    t = np.arange(frames) / 30
    gen = np.random.default_rng(1)
    poses = 0.3 * np.sin(t[:, None] * gen.uniform(1, 6, (1, 165)) + gen.uniform(0, 6, (1, 165)))
    poses[:, :3] = [np.pi / 2, 0, 0]  # standing up in a Z-up world
    trans = np.stack([0 * t, 0.8 * t, 0 * t + 0.95], 1)
    np.savez(path, poses=poses, trans=trans, mocap_frame_rate=30.0)


def timed(fn) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def joint_fit(body, truth_params, bones, noise: float) -> dict:
    """Fit the joints ``bones`` of ``truth_params`` (+ Gaussian noise, metres) and compare."""
    poser = Poser(body, expressions=False)
    with torch.no_grad():
        truth = poser(poser.rotations_of(truth_params), truth_params.transl)[1][:, bones]
    gen = torch.Generator().manual_seed(0)
    target = truth + noise * torch.randn(truth.shape, generator=gen, dtype=truth.dtype)
    finger = torch.tensor(["finger" in body.bone_names[b] for b in bones])
    seconds, (got, _) = timed(lambda: fit_joints(target, bones, finger.tolist(), body))
    with torch.no_grad():
        out = poser(poser.rotations_of(got), got.transl)[1][:, bones]
    err = (out - truth).norm(dim=-1) * 1000
    return {
        "noise_m": noise, "frames": len(truth), "seconds_per_frame": seconds / len(truth),
        "mean_joint_error_mm": {"body": round(float(err[:, ~finger].mean()), 2),
                                "fingers": round(float(err[:, finger].mean()), 2)},
        "jerk_mm_per_frame3": {"input": round(jerk(target), 2), "output": round(jerk(out), 2),
                               "truth": round(jerk(truth), 2)},
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--fit-frames", type=int, default=150)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "motion.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    body = create_body_model("anny")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "m.bvh"
        n = max(args.frames, args.fit_frames)
        mixamo_bvh(body, n, path)
        retarget(bvh_source(path, 30.0), body)  # warm-up
        fast_s, (fast, _) = timed(lambda: retarget(bvh_source(path, 30.0), body))
        slow_s, (slow, _) = timed(lambda: retarget(bvh_source(path, 30.0), body, reference=True))
        amass = Path(tmp) / "a.npz"
        amass_npz(args.frames, amass)
        amass_s, (amass_params, amass_report) = timed(lambda: motion_params(amass, body, 30.0))
    with torch.no_grad():
        agree = float((body(fast[:8]).joints - body(slow[:8]).joints).abs().max())
    # joint fit: the joints of the transferred motion, under Anny's own bone names
    bones = [body.bone_names.index(b[0]) for s, b in TARGET_BONES["anny"].items()
             if s not in ("lower_back", "neck_upper", "jaw") and "eye" not in s]  # fmt: skip
    truth = fast[: args.fit_frames]
    fits = [joint_fit(body, truth, bones, noise) for noise in (0.0, 0.01)]
    result = {
        "machine": f"{platform.machine()}, {args.threads} thread(s)",
        "torch": torch.__version__,
        "note": NOTE,
        "bvh_transfer": {
            "frames": fast.batch_size, "seconds_per_frame": fast_s / fast.batch_size,
            "reference_seconds_per_frame": slow_s / fast.batch_size,
            "speedup_vs_reference": slow_s / fast_s, "max_joint_difference_m": agree,
            "target_seconds_per_frame": 0.05,
        },
        "amass_onto_anny_without_smplx_files": {
            "frames": amass_params.batch_size,
            "seconds_per_frame": amass_s / amass_params.batch_size,
            "floor_shift_m": amass_report["floor"]["shift_m"], "target_seconds_per_frame": 0.05,
        },
        "joint_fit": {"fits": fits, "target_seconds_per_frame": 0.5,
                      "target_mean_joint_error_mm": {"no_noise": {"body": 15, "fingers": 8},
                                                     "noise_1cm": 25}},
    }  # fmt: skip
    print(json.dumps(result, indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
