"""Stage progress that reads well on a terminal and in a log file.

On a terminal (stderr is a tty) a tqdm bar on stderr, with the log lines of the run printed above
it (``tqdm.contrib.logging.logging_redirect_tqdm``) rather than through it. Otherwise (output
redirected to a file, CI) no bar: one log line at the start, one at most every ``log_every_s``
seconds with the count, elapsed time and an estimate of the time left, and one at the end, so a
log file has whole lines only.
"""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger("fabric_jax.pipeline")

__all__ = ["Progress", "eta_text"]


def eta_text(done: float, total: float, elapsed_s: float) -> str:
    """``"12/40 (30%), 5.0 s, about 11.7 s left"`` (no estimate before the first unit is done)."""
    pct = f" ({100.0 * done / total:.0f}%)" if total else ""
    left = ""
    if 0 < done < total:
        left = f", about {_secs(elapsed_s * (total - done) / done)} left"
    return f"{done:g}/{total:g}{pct}, {_secs(elapsed_s)}{left}"


def _secs(s: float) -> str:
    if s < 120:
        return f"{s:.1f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


class Progress:
    """Progress of ``total`` units called ``desc``; a context manager with ``update(n)`` and
    ``set_postfix_str(text)`` like tqdm's. ``enabled=False``: silent. ``tty``: force the bar
    (True) or the log lines (False); default: whether stderr is a terminal."""

    def __init__(self, total: float, desc: str, *, enabled: bool = True, tty: bool | None = None,
                 log_every_s: float = 30.0, unit: str = "steps"):
        if not total >= 0:
            raise ValueError(f"progress {desc!r}: total {total!r} (expected a number >= 0)")
        self.total, self.desc, self.enabled, self.unit = total, desc, bool(enabled), unit
        self.tty = _stderr_is_tty() if tty is None else bool(tty)
        self.log_every_s = float(log_every_s)
        self.n = 0.0
        self.postfix = ""
        self._bar = None
        self._redirect = None
        self._t0 = self._last = time.perf_counter()

    # ------------------------------------------------------------------ context
    def __enter__(self) -> Progress:
        self._t0 = self._last = time.perf_counter()
        if not self.enabled:
            return self
        if self.tty:
            from tqdm.auto import tqdm
            from tqdm.contrib.logging import logging_redirect_tqdm

            self._redirect = logging_redirect_tqdm()
            self._redirect.__enter__()
            self._bar = tqdm(total=self.total, desc=self.desc, leave=False, file=sys.stderr, unit=self.unit)
        else:
            log.info("%s: started, %g %s", self.desc, self.total, self.unit)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        if self._redirect is not None:
            self._redirect.__exit__(exc_type, exc, tb)
            self._redirect = None
        if not self.tty and exc_type is None:
            log.info("%s: done, %s%s", self.desc, eta_text(self.n, self.total, self.elapsed_s), self._post())

    # ------------------------------------------------------------------ updates
    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self._t0

    def update(self, n: float = 1) -> None:
        self.n += n
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(n)
            return
        now = time.perf_counter()
        if now - self._last >= self.log_every_s and self.n < self.total:
            self._last = now
            log.info("%s: %s%s", self.desc, eta_text(self.n, self.total, self.elapsed_s), self._post())

    def set_total(self, total: float) -> None:
        """Change the total once it is known (e.g. the number of figures after drawing them)."""
        if not total >= 0:
            raise ValueError(f"progress {self.desc!r}: total {total!r} (expected a number >= 0)")
        self.total = total
        if self._bar is not None:
            self._bar.total = total
            self._bar.refresh()

    def set_postfix_str(self, text: str) -> None:
        self.postfix = str(text)
        if self._bar is not None:
            self._bar.set_postfix_str(self.postfix)

    def _post(self) -> str:
        return f" ({self.postfix})" if self.postfix else ""


def _stderr_is_tty() -> bool:
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # closed or replaced stream
        return False
