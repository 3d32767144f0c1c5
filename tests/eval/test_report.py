"""The Tab. 7 report: every cell, the best values marked, the orderings checked."""

import math

from xavatar.eval.metrics import METRICS, PARTS
from xavatar.eval.report import claims, hardware, metric_table, write_report


def _means(offset: float) -> dict:
    return {f"{p}/{m}": offset + i + 0.1 * j for i, p in enumerate(PARTS)
            for j, m in enumerate(METRICS)}  # fmt: skip


def test_table_layout_and_best_cells():
    means = {"SMPLX+D": _means(2.0), "SNARF": _means(1.0), "X-Avatar": _means(0.0)}
    means["SNARF"]["face/cd"] = float("nan")
    header, rows = metric_table(means)
    assert len(header) == 1 + 4 * 3 and header[1] == "CD (mm) ↓ All"
    assert header[-1] == "IoU (bbox) ↑ Face"
    assert [r[0] for r in rows] == ["SMPLX+D", "SNARF", "X-Avatar"]
    xa = rows[2]
    assert xa[1] == "**0.00**"  # lowest CD is best
    assert rows[0][7] == "**2.200**"  # highest NC (All) is best: SMPLX+D 2.0 + 0.2
    assert rows[1][3] == "n/a"


def test_claims_and_written_report(tmp_path):
    means = {"SMPLX+D": _means(2.0), "SNARF": _means(1.0), "X-Avatar": _means(0.0)}
    means["X-Avatar"]["all/cd"] = 5.0  # loses to SMPLX+D's 2.0
    c = {x["claim"]: x for x in claims(means)}
    assert c["X-Avatar beats SNARF on Hands CD"]["holds"]
    assert c["X-Avatar beats SNARF on Face CD"]["holds"]
    assert not c["X-Avatar beats SNARF on All CD"]["holds"]  # 5.0 vs SNARF's 1.0
    assert len(c) == 4
    assert not c["X-Avatar beats SMPLX+D on All CD"]["holds"]
    results = {"title": "t", "subject": "s", "frames": 3, "settings": "x", "means": means,
               "timings": {"X-Avatar": {"train_steps": 5, "train_s_per_it": 1.25}},
               "renders": ["renders/a.png"], "render_columns": ["gt", "X-Avatar"],
               "hardware": hardware(), "total_seconds": 12.0}  # fmt: skip
    md, page = write_report(tmp_path, results)
    text, html = md.read_text(), page.read_text()
    for values in means.values():
        for k, v in values.items():
            digits = 2 if k.split("/")[1] in ("cd", "cd_max") else 3
            if not math.isnan(v):
                assert f"{v:.{digits}f}" in text and f"{v:.{digits}f}" in html
    assert "does NOT hold" in text and "1.25" in text and "renders/a.png" in html


def test_texture_table_marks_the_highest_psnr_and_ssim():
    from xavatar.eval.report import texture_table

    means = {"SMPLX+D": _means(0.0), "X-Avatar": _means(0.0)}
    assert texture_table(means) is None  # geometry only: no table
    for name, base in (("SMPLX+D", 20.0), ("X-Avatar", 18.0)):
        for i, part in enumerate(("all", "hands", "face")):
            means[name][f"{part}/psnr"] = base + i
            means[name][f"{part}/ssim"] = 0.5 + 0.1 * i if name == "X-Avatar" else 0.4
    means["X-Avatar"]["hands/psnr"] = float("nan")
    header, rows = texture_table(means)
    assert header == ["Method"] + [f"{t} {p}" for t in ("PSNR (dB) ↑", "SSIM ↑", "PSNR overlap ↑")
                                   for p in ("All", "Hands", "Face")]  # fmt: skip
    assert rows[0][1] == "**20.00**" and rows[1][1] == "18.00"  # PSNR: SMPLX+D best
    assert rows[1][2] == "n/a" and rows[0][2] == "**21.00**"
    assert rows[1][4] == "**0.500**" and rows[0][4] == "0.400"  # SSIM: X-Avatar best
    assert rows[0][7] == "n/a"  # no overlap PSNR in these means
