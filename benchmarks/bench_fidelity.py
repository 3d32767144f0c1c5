"""Does the quick demo's ordering generalise?  The quick-demo pipeline (same sizes, steps and
settings, nothing tuned per subject) on three synthetic subjects the demo never uses — other
seeds and phenotypes — with a table per subject and the mean over them, written to
benchmarks/results/fidelity.json.

    python benchmarks/bench_fidelity.py [--subjects tall_heavy_male short_slim_female child]
                                        [--out DIR]

About 12 minutes per subject on 2 cores.
"""

import argparse
import json
import logging
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from xavatar.demo import demo_settings, run_demo
from xavatar.eval.report import SCAN_CLAIMS

#: Anny phenotypes (gender: 0 male … 1 female; age: 0.33 child, 0.67 young adult; muscle,
#: weight, height, proportions) and seeds (motions, clothes, colours) of the three subjects.
SUBJECTS = {
    "tall_heavy_male": dict(seed=11, phenotype=(0.0, 0.67, 0.6, 0.85, 0.9, 0.5)),
    "short_slim_female": dict(seed=12, phenotype=(1.0, 0.67, 0.3, 0.15, 0.1, 0.5)),
    "child": dict(seed=13, phenotype=(0.5, 0.33, 0.5, 0.45, 0.3, 0.5)),
}
KEYS = ("all/cd", "all/cd_max", "all/nc", "hands/cd", "face/cd", "all/psnr", "face/psnr",
        "hands/psnr", "all/ssim")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subjects", nargs="+", default=list(SUBJECTS), choices=list(SUBJECTS))
    ap.add_argument("--out", type=Path, help="keep the demo folders here")
    ap.add_argument("--results", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    base = demo_settings(quick=True)
    per_subject = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        for name in args.subjects:
            settings = replace(base, synth=replace(base.synth, **SUBJECTS[name]))
            r = run_demo(root / name, settings, force=True)
            per_subject[name] = {
                "phenotype": SUBJECTS[name]["phenotype"], "seed": SUBJECTS[name]["seed"],
                "means": {m: {k: v.get(k) for k in KEYS} for m, v in r["means"].items()},
                "claims": r["claims"], "seconds": r["total_seconds"],
            }  # fmt: skip
            print(f"{name}: " + "; ".join(
                f"{c['claim']} {c['x_avatar']:.2f} vs {c['baseline']:.2f} "
                f"{'holds' if c['holds'] else 'does NOT hold'}" for c in r["claims"]))  # fmt: skip
    methods = list(next(iter(per_subject.values()))["means"])
    mean = {m: {k: float(np.nanmean([s["means"][m][k] if s["means"][m][k] is not None
                                     else np.nan for s in per_subject.values()]))
                for k in KEYS} for m in methods}  # fmt: skip
    holds = {text: sum(any(c["claim"] == text and c["holds"] for c in s["claims"])
                       for s in per_subject.values()) for _, _, text in SCAN_CLAIMS}  # fmt: skip
    for m in methods:
        print(f"mean {m}: " + "  ".join(f"{k} {mean[m][k]:.3f}" for k in KEYS))
    for text, n in holds.items():
        print(f"{text}: holds on {n} of {len(per_subject)} subjects")
    out = {"settings": "the quick demo's settings (xavatar demo --quick) per subject",
           "subjects": per_subject, "mean": mean, "claims_hold": holds,
           "subjects_run": len(per_subject)}  # fmt: skip
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "fidelity.json").write_text(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
