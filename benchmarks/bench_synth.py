"""Time and disk size of the default synthetic subject (``xavatar synth`` defaults), with and
without RGB-D renders.  Writes benchmarks/results/synth.json.

    python benchmarks/bench_synth.py
"""

import json
import tempfile
from pathlib import Path

from xavatar.data.synth.config import SynthConfig
from xavatar.data.synth.subject import synthesize_subject


def main() -> None:
    rows = {}
    for name, cfg in (("default", SynthConfig()), ("default+rgbd", SynthConfig(rgbd=True))):
        with tempfile.TemporaryDirectory() as tmp:
            s = synthesize_subject(Path(tmp) / "subject", cfg)
            frames = sum(t["frames"] for t in s["takes"])
            rows[name] = {"frames": frames, "seconds": s["seconds"], "megabytes": s["bytes"] / 1e6}
            print(f"{name:13s} {frames} frames  {s['seconds']:.1f} s  {s['bytes'] / 1e6:.0f} MB")
    out = Path(__file__).parent / "results" / "synth.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
