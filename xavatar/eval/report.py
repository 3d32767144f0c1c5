"""The comparison report: a table in the layout of the paper's Tab. 7, renders, timings, hardware.

Input is plain data (method → mean metrics from :func:`xavatar.eval.evaluate.evaluate`, timings,
image paths), so a report can be rebuilt from ``results.json`` without re-running anything.
Writes ``report.md`` and a self-contained-looking ``report.html`` (images are relative links).
"""

import html
import math
import os
import platform
from pathlib import Path

from xavatar.eval.metrics import BBOX_DRAWS, PARTS

#: Column blocks of seed Tab. 7: metric key, heading, whether lower is better.
TABLE_METRICS = (
    ("cd", "CD (mm) ↓", True),
    ("cd_max", "CD-MAX (mm) ↓", True),
    ("nc", "NC ↑", False),
    ("iou_bbox", "IoU (bbox) ↑", False),
)
PART_TITLES = {"all": "All", "hands": "Hands", "face": "Face"}
#: How the part box IoUs are estimated (xavatar.eval.metrics), stated under the table.
BBOX_NOTE = (f"for hands and face it is the mean over {BBOX_DRAWS} independent draws of the "
             "surface samples (one draw, the official evaluator's, has the same expectation "
             f"and {BBOX_DRAWS ** 0.5:.0f}× the spread).")  # fmt: skip


def hardware() -> dict:
    """What the numbers were measured on."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "cpu": cpu,
        "cpu_cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
    return info


def _fmt(value: float, key: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.3f}" if key in ("nc", "iou_volume", "iou_bbox", "ssim") else f"{value:.2f}"


def _best(table: dict[str, dict], key: str, lower: bool) -> set[str]:
    vals = {
        m: v[key] for m, v in table.items() if v.get(key) is not None and not math.isnan(v[key])
    }
    if not vals:
        return set()
    target = min(vals.values()) if lower else max(vals.values())
    return {m for m, v in vals.items() if v == target}


def metric_table(means: dict[str, dict[str, float]]) -> tuple[list[str], list[list[str]]]:
    """Header and rows (method first) of the Tab. 7 layout; the best value per column in bold
    (``**x**``).  ``means``: method → {"all/cd": …, …}."""
    header = ["Method"]
    columns = []
    for key, title, lower in TABLE_METRICS:
        for part in PARTS:
            header.append(f"{title} {PART_TITLES[part]}")
            columns.append((f"{part}/{key}", key, lower))
    rows = []
    for method, values in means.items():
        row = [method]
        for full, key, lower in columns:
            cell = _fmt(values.get(full), key)
            if method in _best(means, full, lower) and len(means) > 1:
                cell = f"**{cell}**"
            row.append(cell)
        rows.append(row)
    return header, rows


def volume_table(means: dict[str, dict[str, float]]) -> tuple[list[str], list[list[str]]]:
    """Volumetric IoU (occupancy of uniform samples) per part, beside Tab. 7's bounding-box IoU."""
    header = ["Method"] + [f"volumetric IoU {PART_TITLES[p]}" for p in PARTS]
    rows = [[m] + [_fmt(v.get(f"{p}/iou_volume"), "iou_volume") for p in PARTS]
            for m, v in means.items()]  # fmt: skip
    return header, rows


def texture_table(means: dict[str, dict[str, float]]) -> tuple[list[str], list[list[str]]] | None:
    """PSNR (dB) and SSIM of unshaded renders (:mod:`xavatar.eval.images`) per part, the best
    in bold; None when the run has no texture metrics."""
    if not any("all/psnr" in v for v in means.values()):
        return None
    header, rows = ["Method"], []
    metrics = (("psnr", "PSNR (dB) ↑"), ("ssim", "SSIM ↑"), ("psnr_overlap", "PSNR overlap ↑"))
    for _, title in metrics:
        header += [f"{title} {PART_TITLES[p]}" for p in PARTS]
    for method, values in means.items():
        row = [method]
        for key, _ in metrics:
            for part in PARTS:
                full = f"{part}/{key}"
                cell = _fmt(values.get(full), key)
                if method in _best(means, full, False) and len(means) > 1:
                    cell = f"**{cell}**"
                row.append(cell)
        rows.append(row)
    return header, rows


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _html_table(header: list[str], rows: list[list[str]]) -> str:
    def cell(c: str, tag: str) -> str:
        if c.startswith("**"):
            return f"<{tag}><b>{html.escape(c.strip('*'))}</b></{tag}>"
        return f"<{tag}>{html.escape(c)}</{tag}>"

    head = "".join(cell(h, "th") for h in header)
    body = "".join("<tr>" + "".join(cell(c, "td") for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


#: The paper's headline orderings of the scan comparison (seed Tab. 7): (baseline, metric, text).
SCAN_CLAIMS = (
    ("SNARF", "all/cd", "X-Avatar beats SNARF on All CD"),
    ("SNARF", "hands/cd", "X-Avatar beats SNARF on Hands CD"),
    ("SNARF", "face/cd", "X-Avatar beats SNARF on Face CD"),
    ("SMPLX+D", "all/cd", "X-Avatar beats SMPLX+D on All CD"),
)
#: ... and of the RGB-D comparison (seed Tab. 9: 4.48 / 4.85 vs PINA's 4.78 / 7.37 mm).
RGBD_CLAIMS = (
    ("PINA", "all/cd", "X-Avatar beats PINA on All CD"),
    ("PINA", "hands/cd", "X-Avatar beats PINA on Hands CD"),
)
#: Heading of the metric table per comparison.
TABLE_TITLES = {
    "scan": "Animation on unseen test poses (layout of X-Avatar Tab. 7)",
    "rgbd": "Learned from one RGB-D view per frame, animated on unseen test poses, measured "
    "on the full test scans (layout of X-Avatar Tab. 9)",
}


def claims(means: dict[str, dict[str, float]], comparisons=SCAN_CLAIMS) -> list[dict]:
    """The paper's headline orderings (``comparisons``: (baseline, metric, text) triples),
    checked on this run's numbers."""
    out = []
    for other, key, text in comparisons:
        if "X-Avatar" in means and other in means:
            a, b = means["X-Avatar"][key], means[other][key]
            out.append({"claim": text, "x_avatar": a, "baseline": b, "holds": bool(a < b)})
    return out


def write_report(out: str | Path, results: dict) -> tuple[Path, Path]:
    """Write ``report.md`` and ``report.html`` into ``out``.

    ``results``: {"title", "subject", "settings", "means": {method: means},
    "timings": {method: {"train_s_per_it", "train_seconds", "animate_s_per_frame", ...}},
    "renders": [relative png paths], "render_columns": [...], "hardware", "total_seconds",
    "frames"}; optional "comparison": "scan" (default, Tab. 7) or "rgbd" (Tab. 9), which
    picks the table heading and the orderings checked.
    """
    out = Path(out)
    means = results["means"]
    header, rows = metric_table(means)
    bheader, brows = volume_table(means)
    texture = texture_table(means)
    texture_text = ("Texture: the prediction and the ground-truth scan rendered unshaded from "
                    "the same fixed cameras around each test frame; PSNR and SSIM over the union "
                    "of both silhouettes (silhouette errors count), PSNR overlap over the pixels "
                    "both cover (the texture alone); whole views and crops around the face and "
                    "each hand.")  # fmt: skip
    timing_header = [
        "Method",
        "train steps",
        "train s/it (median)",
        "train total (s)",
        "animate s/frame",
        "mesh resolution",
    ]
    timing_rows = []
    for method, t in results["timings"].items():

        def num(key, fmt="{:.2f}", t=t):
            v = t.get(key)
            return "–" if v is None else fmt.format(v)

        timing_rows.append(
            [
                method,
                num("train_steps", "{:d}"),
                num("train_s_per_it"),
                num("train_seconds", "{:.1f}"),
                num("animate_s_per_frame"),
                num("resolution", "{:d}"),
            ]
        )
    hw = results["hardware"]
    hw_text = (
        f"{hw['cpu']}, {hw['cpu_cores']} cores ({hw['torch_threads']} torch threads), "
        f"GPU: {hw['gpu'] or 'none'}; torch {hw['torch']}, Python {hw['python']}"
    )
    rgbd = results.get("comparison") == "rgbd"
    checks = claims(means, RGBD_CLAIMS if rgbd else SCAN_CLAIMS)
    table_title = TABLE_TITLES["rgbd" if rgbd else "scan"]
    columns = " | ".join(results.get("render_columns", []))

    md = [
        f"# {results['title']}",
        "",
        f"Subject: `{results['subject']}` — {results['frames']} unseen test frames "
        f"(poses, hand gestures and expressions disjoint from training).",
        "",
        f"Settings: {results['settings']}",
        "",
        f"## {table_title}",
        "",
        _md_table(header, rows),
        "",
        f"IoU is the official evaluator's axis-aligned bounding-box IoU (what the paper's "
        f"IoU column is); {BBOX_NOTE} Volumetric IoU (occupancy of uniform samples in both "
        "boxes):",
        "",
        _md_table(bheader, brows),
        "",
    ]
    if texture:
        md += [texture_text, "", _md_table(*texture), ""]
    md += [
        "## The paper's orderings on this run",
        "",
    ]
    for c in checks:
        mark = "holds" if c["holds"] else "does NOT hold"
        md.append(f"- {c['claim']}: {c['x_avatar']:.2f} vs {c['baseline']:.2f} mm — {mark}")
    md += [
        "",
        "## Timings",
        "",
        _md_table(timing_header, timing_rows),
        "",
        f"Total demo time: {results['total_seconds']:.0f} s. Hardware: {hw_text}.",
        "",
        "## Renders (test frames)",
        "",
        f"Columns: {columns}",
        "",
    ]
    md += [f"![{Path(p).stem}]({p})" for p in results["renders"]]
    md_path = out / "report.md"
    md_path.write_text("\n".join(md) + "\n")

    style = (
        "body{font-family:sans-serif;margin:2em;max-width:90em}"
        "table{border-collapse:collapse;margin:1em 0}"
        "td,th{border:1px solid #bbb;padding:.3em .6em;text-align:right}"
        "td:first-child,th:first-child{text-align:left}img{max-width:100%}"
    )
    items = "".join(
        f"<li>{html.escape(c['claim'])}: {c['x_avatar']:.2f} vs {c['baseline']:.2f} mm — "
        f"<b>{'holds' if c['holds'] else 'does NOT hold'}</b></li>"
        for c in checks
    )
    images = "".join(
        f'<p><img src="{html.escape(p)}" alt="{html.escape(Path(p).stem)}"></p>'
        for p in results["renders"]
    )
    page = (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'>"
        f"<title>{html.escape(results['title'])}</title><style>{style}</style></head><body>"
        f"<h1>{html.escape(results['title'])}</h1>"
        f"<p>Subject: <code>{html.escape(str(results['subject']))}</code> — "
        f"{results['frames']} unseen test frames.</p>"
        f"<p>Settings: {html.escape(str(results['settings']))}</p>"
        f"<h2>{html.escape(table_title)}</h2>"
        f"{_html_table(header, rows)}"
        f"<p>IoU is the official evaluator's bounding-box IoU; {html.escape(BBOX_NOTE)} "
        "Volumetric IoU:</p>"
        f"{_html_table(bheader, brows)}"
        f"{f'<p>{html.escape(texture_text)}</p>' + _html_table(*texture) if texture else ''}"
        f"<h2>The paper's orderings on this run</h2><ul>{items}</ul>"
        f"<h2>Timings</h2>{_html_table(timing_header, timing_rows)}"
        f"<p>Total demo time: {results['total_seconds']:.0f} s. Hardware: "
        f"{html.escape(hw_text)}.</p>"
        f"<h2>Renders (test frames)</h2><p>Columns: {html.escape(columns)}</p>{images}"
        f"<p>Open this folder in the viewer: <code>xavatar view {html.escape(str(out))}</code></p>"
        f"</body></html>"
    )
    html_path = out / "report.html"
    html_path.write_text(page)
    return md_path, html_path
