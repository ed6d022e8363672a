"""Progress bars on stderr: tqdm's, redrawn at most every ``LOG_INTERVAL_S`` where stderr is
not a terminal (a log file, a scheduler's capture), so a day-long render leaves a line a
minute in its log, not ten carriage-return redraws a second."""

from __future__ import annotations

import sys

from tqdm import tqdm

LOG_INTERVAL_S = 60.0     # [s] between redraws into a file or pipe


def progress_bar(*args, **kw) -> tqdm:
    """``tqdm(*args, **kw)``, with ``mininterval`` and ``maxinterval`` ``LOG_INTERVAL_S``
    (unless given) where its stream (``file``, default stderr) is not a terminal."""
    stream = kw.get("file") or sys.stderr
    if not getattr(stream, "isatty", lambda: False)():
        kw.setdefault("mininterval", LOG_INTERVAL_S)
        kw.setdefault("maxinterval", LOG_INTERVAL_S)    # tqdm's monitor forces one each 10 s
    return tqdm(*args, **kw)
