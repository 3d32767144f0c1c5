"""Animation cost per frame: fast mode (marching cubes in canonical space, forward skinning)
vs exact mode (the faithful reference: extraction on a posed grid with root finding for every
query), on a quick-preset run (one of every --every motion frames).
Writes benchmarks/results/animate.json.

    python benchmarks/bench_animate.py [--run RUN --motion TAKE]

Without --run it synthesises a small subject and trains 30 quick steps first (a few minutes).
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from xavatar.animate.animator import animate


def _tiny_run(root: Path) -> tuple[Path, Path]:
    from xavatar.data.synth.config import SynthConfig
    from xavatar.data.synth.subject import synthesize_subject
    from xavatar.methods import get_method

    subject = root / "subject"
    synthesize_subject(subject, SynthConfig(train_takes=1, test_takes=1, frames=4, test_frames=2))
    get_method("xavatar").fit(
        subject, root / "run", get_method("xavatar").config("quick"), max_steps=30
    )
    return root / "run", subject / "test" / "Take1"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path)
    ap.add_argument("--motion", type=Path)
    ap.add_argument("--every", type=int, default=2, help="animate every n-th motion frame")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "animate.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run, motion = (args.run, args.motion) if args.run else _tiny_run(tmp)
        report = {"run": str(run)}

        def timed(mode: str, res: int) -> float:
            start = time.perf_counter()
            s = animate(run, motion, tmp / f"{mode}{res}", resolution=res, mode=mode,
                        every=args.every, force=True)  # fmt: skip
            per = s["seconds_per_frame"]
            print(f"{mode:5s} {res:3d}³: {per:6.2f} s/frame ({time.perf_counter() - start:.0f} s)")
            return per

        for res in (128, 256):
            report[f"fast_{res}_s_per_frame"] = timed("fast", res)
        # the exact path (root finding for every grid query) is the faithful reference; it is
        # measured at 64³ because at 128³ it takes minutes per frame on a CPU
        report["fast_64_s_per_frame"] = timed("fast", 64)
        report["exact_64_s_per_frame"] = timed("exact", 64)
        report["ratio_exact_vs_fast_64"] = (
            report["exact_64_s_per_frame"] / report["fast_64_s_per_frame"]
        )
        print(f"fast vs exact (reference) at 64³: {report['ratio_exact_vs_fast_64']:.1f}x")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
