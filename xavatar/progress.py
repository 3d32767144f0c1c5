"""Progress of long stages, on a terminal and in plain logs alike.

tqdm draws a bar on a terminal but hides itself when stderr is not one (CI, nohup, a file), so a
15-minute stage would print nothing there; :class:`Progress` then logs a line at least every
``PROGRESS_SECONDS`` instead: count, rate, ETA and the latest postfix (e.g. the loss).
"""

import logging
import sys
import time
from collections.abc import Iterable, Iterator

from tqdm import tqdm

log = logging.getLogger("xavatar")
#: Seconds between progress lines when stderr is not a terminal.
PROGRESS_SECONDS = 30.0


def duration(seconds: float) -> str:
    """Seconds as H:MM:SS."""
    seconds = int(round(max(seconds, 0.0)))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class Progress:
    """``for x in Progress(items, "train", total=n, unit="it")`` — or ``update()`` by hand.

    ``initial``: items already done (a resumed run); ``enabled=False``: silent (DDP ranks > 0).
    """

    def __init__(self, iterable: Iterable | None = None, desc: str = "", total: int | None = None,
                 unit: str = "it", initial: int = 0, enabled: bool = True,
                 every: float | None = None) -> None:  # fmt: skip
        self.iterable, self.desc, self.unit = iterable, desc, unit
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = initial + len(iterable)
        self.total, self.count, self.initial = total, initial, initial
        self.postfix: dict[str, str] = {}
        terminal = sys.stderr.isatty()
        self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit,
                        disable=not (enabled and terminal))  # fmt: skip
        self.every = (
            None if terminal or not enabled else (PROGRESS_SECONDS if every is None else every)
        )
        self.start = self.last = time.perf_counter()

    def __iter__(self) -> Iterator:
        try:
            for item in self.iterable:
                yield item
                self.update()
        finally:
            self.close()

    def set_postfix(self, **values) -> None:
        self.postfix = {k: str(v) for k, v in values.items()}
        self.bar.set_postfix(self.postfix)

    def update(self, n: int = 1) -> None:
        self.count += n
        self.bar.update(n)
        now = time.perf_counter()
        if self.every is not None and (now - self.last >= self.every or self.count == self.total):
            self.last = now
            log.info(self.line(now))

    def line(self, now: float | None = None) -> str:
        """ "desc 12/400 it  1.87 s/it  ETA 0:12:05  loss=0.5" for the items done so far."""
        now = time.perf_counter() if now is None else now
        done = self.count - self.initial
        per = (now - self.start) / done if done else 0.0
        text = (
            f"{self.desc} {self.count}/{self.total if self.total is not None else '?'} {self.unit}"
        )
        text += f"  {per:.2f} s/{self.unit}"
        if self.total is not None:
            text += f"  ETA {duration(per * (self.total - self.count))}"
        return text + "".join(f"  {k}={v}" for k, v in self.postfix.items())

    def close(self) -> None:
        self.bar.close()
