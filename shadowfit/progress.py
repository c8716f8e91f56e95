"""A plain-text progress bar for long commands, written to stderr.

On a terminal the bar redraws in place; elsewhere (logs, pipes, CI) each
update is its own line, so progress stays readable in a captured log.
"""

from __future__ import annotations

import sys
import time

BAR_WIDTH = 24  # characters


class ProgressBar:
    """Report ``done`` of ``total`` steps with the elapsed time.

    Args:
        label: what is being done, e.g. "synth".
        stream: where to write (default: sys.stderr).
        transient: a bar for a step that repeats (the poses of one model evaluation): on a
            terminal it is erased when complete, and elsewhere it writes nothing (one line per
            pose of every evaluation would flood a log).
    """

    def __init__(self, label: str, stream=None, transient: bool = False):
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.start = time.perf_counter()
        self.interactive = bool(getattr(self.stream, "isatty", lambda: False)())
        self.transient = transient

    def __call__(self, done: int, total: int, note: str = "") -> None:
        if self.transient and not self.interactive:
            return
        filled = BAR_WIDTH * done // max(total, 1)
        bar = "#" * filled + "-" * (BAR_WIDTH - filled)
        elapsed = time.perf_counter() - self.start
        line = f"{self.label} [{bar}] {done}/{total} {elapsed:6.1f} s {note}".rstrip()
        if self.interactive and self.transient:
            self.stream.write("\r\x1b[K" if done >= total else "\r" + line + "\x1b[K")
        elif self.interactive:
            end = "\n" if done >= total else ""
            self.stream.write("\r" + line + "\x1b[K" + end)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
