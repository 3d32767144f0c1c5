"""Viewer responsiveness: seconds from a slider change to the new mesh being served, at the
viewer's drag and default (rest) resolutions, vs the full-resolution reference path (the mesh
``xavatar animate`` extracts by default, resolution 256); plus page load and the first screenshot
in headless Chromium.  Writes benchmarks/results/viewer.json.

    python benchmarks/bench_viewer.py [--run RUN] [--threads 2]

RUN: an X-Avatar run folder (default: demo_out/runs/xavatar, made by ``xavatar demo --quick``).
"""

import argparse
import json
import os
import socket
import statistics
import tempfile
import time
import urllib.request
from pathlib import Path

import torch

from xavatar.eval.report import hardware
from xavatar.methods import load_run
from xavatar.viewer import Viewer

REFERENCE_RESOLUTION = 256  # xavatar animate's default


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", type=Path, default=Path("demo_out/runs/xavatar"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "viewer.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    t0 = time.perf_counter()
    viewer = Viewer([args.run], port=free_port())
    start = time.perf_counter() - t0
    t0 = time.perf_counter()
    with urllib.request.urlopen(viewer.url, timeout=30) as r:
        page_bytes = len(r.read())
    page_http = time.perf_counter() - t0
    sliders = ["left arm/elbow bend", "right leg/knee bend", "body/bend forward"]
    results = {}
    for label, res in (("drag", viewer.drag_resolution), ("default", viewer.resolution)):
        times = []
        for k in range(args.repeats):
            value = 0.3 + 0.2 * k
            times.append(viewer.set(values={sliders[k % 3]: value}, resolution=res))
        results[label] = {"resolution": res, "seconds": times, "median": statistics.median(times)}
    hand = [viewer.set(values={"left hand/curl": 0.4 + 0.3 * k}) for k in range(args.repeats)]
    vertices = len(viewer.meshes[0].vertices)
    shot = None
    try:
        from xavatar.viewer.browser import screenshot

        with tempfile.TemporaryDirectory() as tmp:
            shot = screenshot(viewer.url, Path(tmp) / "shot.png", settle=3.0)
    except Exception as exc:  # no chromium here: leave it out
        print(f"screenshot skipped: {exc}")
    viewer.close()

    model, _ = load_run(args.run)
    params = model.body.zero_params(1)
    body = params.body_pose.view(1, -1, 3)
    body[0, 0, 0] = 0.3
    extract = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        model.posed_meshes(params, viewer.resolution, "fast")(0)
        extract.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    ref = model.posed_meshes(params, REFERENCE_RESOLUTION, "fast")(0)
    reference = time.perf_counter() - t0

    out = {
        "run": str(args.run),
        "what": "seconds from a slider change (Python API, the same path as a GUI callback) "
        "to the re-extracted, coloured mesh being sent to the browser; one X-Avatar run",
        "viewer_start_s": start,
        "page_http_s": page_http,
        "page_bytes": page_bytes,
        "chromium_screenshot_s": shot,
        "slider_update_drag": results["drag"],
        "slider_update_default": results["default"],
        "extraction_only_default_median_s": statistics.median(extract),
        "hand_slider_update_default_median_s": statistics.median(hand),
        "default_resolution_vertices": vertices,
        "reference_resolution": REFERENCE_RESOLUTION,
        "reference_s": reference,
        "reference_vertices": len(ref.vertices),
        "speedup_default_vs_reference": reference / results["default"]["median"],
        "meets_0_5_s_at_default": results["default"]["median"] <= 0.5,
        "load_average": os.getloadavg(),
        "hardware": hardware(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items() if k != "hardware"}, indent=1))


if __name__ == "__main__":
    main()
