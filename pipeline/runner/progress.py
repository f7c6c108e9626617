"""Progress per stage: a live bar on a terminal, plain log lines otherwise."""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger("pipeline.progress")


class StageProgress:
    """Counts tasks done out of a total for one stage step."""

    def __init__(self, stage: str, total: int, *, log_every_s: float = 10.0) -> None:
        self.stage = stage
        self.total = total
        self.done = 0
        self.start = time.monotonic()
        self._last_log = 0.0
        self._every = log_every_s
        self._bar = None
        if total and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=stage, unit="task", leave=False)

    def advance(self, n: int = 1) -> None:
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
            return
        now = time.monotonic()
        if self.done == self.total or now - self._last_log >= self._every:
            self._last_log = now
            log.info(
                "%s: %d/%d tasks done (%.1f s)",
                self.stage,
                self.done,
                self.total,
                now - self.start,
            )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
