"""One ablation row: X-Avatar alone on a demo's subject and settings, with changed fields.

Fits X-Avatar with the demo's config (``xavatar.demo.method_config``) plus ``--set`` fields,
animates the demo's test takes at the demo's resolution (and any ``--resolutions``), evaluates
them as the demo does, writes the row into benchmarks/results/ablation_quick.json and prints
the metrics that come out worse than the quick demo's (benchmarks/results/demo_quick.json,
same 12 test scans in both demos).

    python benchmarks/bench_ablation.py ROW --change "what differs" [--demo quick|default]
        [--set train.lr=2.5e-4 model.residual_scale_hands=0.0] [--steps N]
        [--resolutions 192 384] [--out DIR]
    python benchmarks/bench_ablation.py ROW --change "what differs" --run RUN --subject DIR
        [--resolutions 384]    # re-mesh and evaluate a trained run (a demo's runs/xavatar)

The config is the demo's X-Avatar, ``DemoSettings.method_overrides`` included: ``--demo
default`` trains at the default demo's 2.5e-4 (rows measured before it, at the quick rate,
need ``--set train.lr=1e-3 train.texture_lr_scale=2.0``).  ``--out DIR`` keeps the subject
(DIR/subject_DEMO, synthesised once and reused) and the runs (DIR/arms/ROW; an existing one
is refused).  About 7 minutes a default-demo row on 2 cores (measured at 256³, on a slower
machine hour), 3 a quick-demo one.
"""

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

from xavatar.demo import DEMO_PRESETS, method_config
from xavatar.errors import XAvatarError
from xavatar.eval.report import TABLE_METRICS
from xavatar.methods import METHODS, parse_field, set_fields

RESULTS = Path(__file__).parent / "results"
#: Geometry metrics where lower is better (the report's own table says which).
LOWER_IS_BETTER = {key for key, _, lower in TABLE_METRICS if lower}


def worse_than(mean: dict, reference: dict) -> list[str]:
    """The metrics of ``mean`` below ``reference`` (CD and CD-MAX: above)."""
    worse = []
    for key, ref in reference.items():
        if not isinstance(ref, (int, float)) or key not in mean:
            continue
        lower = key.split("/")[1] in LOWER_IS_BETTER
        if (mean[key] > ref) if lower else (mean[key] < ref):
            worse.append(f"{key} {mean[key]:.4f} vs {ref:.4f}")
    return worse


def main() -> None:
    from xavatar.animate.animator import animate
    from xavatar.data.synth.subject import synthesize_subject
    from xavatar.data.xhumans import Subject
    from xavatar.eval.evaluate import evaluate

    ap = argparse.ArgumentParser()
    ap.add_argument("row", help="name of the row in ablation_quick.json")
    ap.add_argument("--change", required=True, help="what the row changes, in words")
    ap.add_argument("--demo", choices=list(DEMO_PRESETS),
                    help="the demo whose subject and settings to use (default: quick; with "
                         "--run: required)")  # fmt: skip
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--steps", type=int, help="training steps (default: the demo's)")
    ap.add_argument("--resolutions", nargs="*", type=int, default=[],
                    help="also mesh and evaluate at these marching-cubes resolutions")  # fmt: skip
    ap.add_argument("--out", type=Path, help="keep the subject and the runs here")
    ap.add_argument("--run", type=Path, help="a trained X-Avatar run to evaluate (no fit)")
    ap.add_argument("--subject", type=Path,
                    help="the demo's subject, already synthesised (with --run: the run's)")
    ap.add_argument("--results", type=Path, default=RESULTS)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.run and args.demo is None:
        ap.error("--run needs --demo: the resolution and sizes of the demo the run came from")
    args.demo = args.demo or "quick"
    settings = DEMO_PRESETS[args.demo]
    method = METHODS["xavatar"]
    config = method_config(method, settings)
    try:
        fields = dict(parse_field(text) for text in args.set)
        if args.steps:
            fields.update({"train.steps": args.steps, "train.val_every": args.steps})
        set_fields(config, fields, strict=True)  # a misspelt name stops here
    except XAvatarError as e:
        ap.error(f"--set: {e}")
    if args.run and not args.subject:
        ap.error("--run needs --subject, the subject it was trained on")
    if args.run and (args.set or args.steps):
        ap.error("--run evaluates a trained run: --set and --steps do not apply")
    if args.run:
        from xavatar.run import read_run_record

        try:
            record = read_run_record(args.run)
        except XAvatarError as e:
            ap.error(f"--run: {e}")
        if record.method != "xavatar":
            ap.error(f"--run {args.run} is a {record.method} run, not an X-Avatar one")
    reference = json.loads((args.results / "demo_quick.json").read_text())["means"]["X-Avatar"]

    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        subject = args.subject or root / f"subject_{args.demo}"
        if not args.subject and not (subject / ".synthesised").exists():
            synthesize_subject(subject, settings.synth, force=subject.exists())
            (subject / ".synthesised").write_text(args.demo)
        arm = root / "arms" / args.row
        if arm.exists():
            raise SystemExit(f"{arm} exists: pick another row name or remove it")
        t0 = time.perf_counter()
        if args.run:
            run, fit, train_s = args.run, {}, None
        else:
            run = arm / "run"
            fit = method.fit(subject, run, config)
            train_s = round(time.perf_counter() - t0, 1)
        takes = Subject.open(subject).all_takes("test")
        rows = {}
        # a trained run is re-meshed at the --resolutions alone (its demo has the demo's)
        first = [] if args.run and args.resolutions else [settings.resolution]
        for res in dict.fromkeys([*first, *args.resolutions]):
            pred = arm / f"pred{res}"
            for take in takes:
                animate(run, take.path, pred / take.name, resolution=res)
            ev = evaluate(pred, subject, "test", arm / f"metrics{res}.json",
                          samples=settings.samples, views=settings.views,
                          image_size=settings.image_size)  # fmt: skip
            mean = {k: v for k, v in ev["mean"].items() if isinstance(v, (int, float))}
            worse = worse_than(mean, reference)
            name = args.row if res == settings.resolution else f"{args.row}_at{res}"
            rows[name] = {
                "change": args.change + ("" if res == settings.resolution
                                         else f", meshed at {res}^3"),
                "demo": args.demo, "set": fields, "resolution": res,
                **({"run": str(args.run)} if args.run else {}),
                **{k: round(v, 4) for k, v in mean.items()},
                "s_per_it": fit.get("s_per_it"), "train_seconds": train_s,
                "worse_than_quick_demo": len(worse),
            }  # fmt: skip
            print(f"{name}: All {mean['all/cd']:.3f} Hands {mean['hands/cd']:.3f} "
                  f"Face {mean['face/cd']:.3f} CD-MAX {mean['all/cd_max']:.1f} "
                  f"NC {mean['all/nc']:.4f} PSNR {mean['all/psnr']:.2f}; "
                  f"worse than the quick demo on {len(worse)} of the metrics")  # fmt: skip
            for line in worse:
                print("   ", line)
    path = args.results / "ablation_quick.json"
    data = json.loads(path.read_text())
    data["rows"].update(rows)
    path.write_text(json.dumps(data, indent=1, default=str) + "\n")


if __name__ == "__main__":
    main()
