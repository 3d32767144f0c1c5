"""Progress lines on a non-terminal (pytest's captured stderr is not a terminal)."""

import logging

from xavatar.progress import Progress, duration


def test_progress_logs_count_rate_eta_and_postfix(caplog):
    with caplog.at_level(logging.INFO, logger="xavatar"):
        bar = Progress(range(3), "stage", unit="frame", every=0.0)
        seen = []
        for i in bar:
            bar.set_postfix(loss=f"{i / 10:.1f}")
            seen.append(i)
    lines = [r.getMessage() for r in caplog.records]
    assert seen == [0, 1, 2] and len(lines) == 3
    assert lines[0].startswith("stage 1/3 frame  ") and "ETA 0:00:00" in lines[0]
    assert lines[-1].startswith("stage 3/3 frame") and lines[-1].endswith("loss=0.2")


def test_resumed_progress_and_silent_ranks(caplog):
    with caplog.at_level(logging.INFO, logger="xavatar"):
        bar = Progress(desc="train", total=10, initial=8, every=1e9)
        bar.update()  # not due yet
        bar.update()  # the last item is always logged
        Progress(desc="rank1", total=2, enabled=False, every=0.0).update(2)
    assert [r.getMessage().split("  ")[0] for r in caplog.records] == ["train 10/10 it"]


def test_duration():
    assert duration(3725.4) == "1:02:05" and duration(-3) == "0:00:00"
