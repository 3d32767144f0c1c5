"""The demo's comparison as a benchmark: runs `xavatar demo` (quick by default; `--rgbd`: the
RGB-D comparison) and writes its table, the paper's orderings and the timings to
benchmarks/results/demo_<preset>.json (demo_rgbd_<preset>.json).  `--from-demo DIR` reads a
finished demo folder's results.json instead of running one.

    python benchmarks/bench_demo.py [--default] [--rgbd] [--out DIR | --from-demo DIR]
"""

import argparse
import json
import logging
import tempfile
from pathlib import Path

from xavatar.demo import demo_settings, run_demo


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--default", action="store_true", help="the 60-minute default demo")
    ap.add_argument("--rgbd", action="store_true", help="the RGB-D comparison (demo --rgbd)")
    ap.add_argument("--out", type=Path, help="keep the demo folder here")
    ap.add_argument("--from-demo", type=Path, help="a finished demo folder to read instead")
    ap.add_argument("--results", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")  # the demo's stage lines
    name = ("rgbd_" if args.rgbd else "") + ("default" if args.default else "quick")
    if args.from_demo:
        r = json.loads((args.from_demo / "results.json").read_text())
    else:
        with tempfile.TemporaryDirectory() as tmp:
            settings = demo_settings(not args.default, args.rgbd)
            r = run_demo(args.out or Path(tmp) / "demo", settings)
    keep = {k: r[k] for k in ("settings", "means", "timings", "claims", "hardware",
                              "total_seconds", "frames")}  # fmt: skip
    for c in r["claims"]:
        print(f"{c['claim']}: {c['x_avatar']:.2f} vs {c['baseline']:.2f} mm "
              f"(ratio {c['baseline'] / c['x_avatar']:.2f}x)")  # fmt: skip
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / f"demo_{name}.json").write_text(json.dumps(keep, indent=1, default=str))


if __name__ == "__main__":
    main()
