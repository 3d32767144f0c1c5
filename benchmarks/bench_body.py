"""Body-model forward cost: xavatar's interface vs. the backend's own forward (reference).

    python benchmarks/bench_body.py [--batch 1 16] [--repeats 20]

Prints ms per call and the ratio, and writes benchmarks/results/body.json.  The interface does
more than the raw backend (rest → canonical-relative transforms, frame conversion), so the ratio
is its overhead.
"""

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from xavatar.body import create_body_model
from xavatar.body.smplx_synthetic import write_synthetic_smplx


def timed(fn, repeats):
    fn()  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats * 1e3


def backend_forward(body, p):
    """The backend's own forward pass for the same parameters (the reference)."""
    if body.name == "anny":
        local = torch.eye(4).repeat(p.batch_size, body.num_bones, 1, 1)
        return body._anny(pose_parameters=local, facial_actions=p.expression,
                          phenotype_kwargs=body.subject_shape)  # fmt: skip
    return body._smplx(
        body_pose=p.body_pose, left_hand_pose=p.left_hand_pose, right_hand_pose=p.right_hand_pose,
        global_orient=p.global_orient, jaw_pose=p.jaw_pose, leye_pose=p.eye_pose[:, :3],
        reye_pose=p.eye_pose[:, 3:], expression=p.expression, transl=p.transl,
        betas=body.subject_shape.expand(p.batch_size, -1),
    )  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "body.json")
    args = ap.parse_args()
    torch.set_num_threads(2)
    smplx_dir = Path("/tmp/xavatar-bench-smplx")
    write_synthetic_smplx(smplx_dir)
    rows = []
    with torch.no_grad():
        for name, directory in (("anny", None), ("smplx", smplx_dir)):
            body = create_body_model(name, directory)
            for b in args.batch:
                p = body.zero_params(b)
                p.body_pose.normal_(0, 0.3)
                p.left_hand_pose.normal_(0, 0.3)
                ours = timed(lambda body=body, p=p: body(p), args.repeats)
                ref = timed(lambda body=body, p=p: backend_forward(body, p), args.repeats)
                rows.append({"model": name, "batch": b, "xavatar_ms": ours, "backend_ms": ref,
                             "ratio": ours / ref})  # fmt: skip
                print(f"{name:6s} B={b:3d}  xavatar {ours:7.2f} ms  backend {ref:7.2f} ms  "
                      f"ratio {ours / ref:4.2f}x")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    machine = f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads"
    report = {"machine": machine, "torch": torch.__version__, "results": rows}
    args.out.write_text(json.dumps(report, indent=1))
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
