"""The demo's comparison as a benchmark: runs `xavatar demo` (quick by default) and writes its
table, the paper's orderings and the timings to benchmarks/results/demo_<preset>.json.

    python benchmarks/bench_demo.py [--default] [--out DIR]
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
    ap.add_argument("--out", type=Path, help="keep the demo folder here")
    ap.add_argument("--results", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")  # the demo's stage lines
    name = "default" if args.default else "quick"
    with tempfile.TemporaryDirectory() as tmp:
        r = run_demo(args.out or Path(tmp) / "demo", demo_settings(not args.default))
    keep = {k: r[k] for k in ("settings", "means", "timings", "claims", "hardware",
                              "total_seconds", "frames")}  # fmt: skip
    for c in r["claims"]:
        print(f"{c['claim']}: {c['x_avatar']:.2f} vs {c['baseline']:.2f} mm "
              f"(ratio {c['baseline'] / c['x_avatar']:.2f}x)")  # fmt: skip
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / f"demo_{name}.json").write_text(json.dumps(keep, indent=1, default=str))


if __name__ == "__main__":
    main()
