"""Progress bars on a terminal only. tqdm draws a bar with carriage returns and escape codes; in a
log file those are junk, so a bar is drawn only where its stream (stderr) is a terminal, and a log
gets the plain progress lines (``tqdm.write``) alone."""

from __future__ import annotations


def bar_disabled(progress: bool) -> bool | None:
    """tqdm's ``disable`` for a command's ``progress``: True without progress (``--quiet``), else
    None, with which tqdm draws the bar only when stderr is a terminal."""
    return None if progress else True
