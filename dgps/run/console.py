"""What a training run prints: Warp's banners kept below the console, and the loop's warnings
folded into a count on the progress bar (every one of them stays in train.log).

A default planar3 run logs dozens of per-condition warnings ("condition k infeasible ...
capped", "keeps its previous controller"): useful in the log, noise between progress-bar
updates. On the console they become the bar's `warn=<k>` and one line at the end.
"""
from __future__ import annotations

import logging
import os
import sys
from contextlib import contextmanager

__all__ = ["quiet_warp", "WarningCounter", "folded_warnings"]


def quiet_warp() -> None:
    """Warp's initialization greeting and its per-module "load on device" lines (log level INFO)
    off the console; Warp's own warnings and errors still show. DGPS_WARP_LOG=info keeps them."""
    if os.environ.get("DGPS_WARP_LOG", "").lower() == "info":
        return
    import warp

    warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)


class WarningCounter(logging.Filter):
    """A console-handler filter: drops WARNING records of the `dgps` loggers and counts them
    (ERROR and above, and other libraries' warnings, pass)."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0
        self._last: logging.LogRecord | None = None

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno == logging.WARNING and (record.name == "dgps" or record.name.startswith("dgps.")):
            if record is not self._last:  # one record passes every console handler in turn
                self.count += 1
                self._last = record
            return False
        return True


def _console_handlers(logger: logging.Logger) -> list[logging.Handler]:
    """The logger's handlers that write to the terminal (stdout or stderr; not train.log)."""
    return [h for h in logger.handlers if isinstance(h, logging.StreamHandler)
            and not isinstance(h, logging.FileHandler) and getattr(h, "stream", None) in (sys.stdout, sys.stderr)]


@contextmanager
def folded_warnings(fold: bool = True):
    """Inside, with `fold`: the root logger's console handlers skip the dgps warnings and count
    them (the file handler of train.log is untouched). Yields the WarningCounter (its count stays
    0 without `fold`)."""
    counter = WarningCounter()
    handlers = _console_handlers(logging.getLogger()) if fold else []
    for h in handlers:
        h.addFilter(counter)
    try:
        yield counter
    finally:
        for h in handlers:
            h.removeFilter(counter)
