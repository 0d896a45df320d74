"""Helpers for tests that run the real ``emts`` entry point in a subprocess."""

from __future__ import annotations

import subprocess
import sys

EMTS = [sys.executable, "-m", "emts.cli"]


def run_cli(*args, timeout: float = 400, **kw) -> subprocess.CompletedProcess:
    """``emts ARGS...`` with captured text output."""
    return subprocess.run([*EMTS, *args], capture_output=True, text=True, timeout=timeout, **kw)


def one_line_error(stderr: str) -> str:
    """The single line of a clean CLI error (fails the test on a traceback or several lines);
    the audio backend's ALSA chatter and ``emts: note`` lines are not part of the error."""
    lines = [ln for ln in stderr.splitlines() if ln.strip() and "ALSA" not in ln and not ln.startswith("emts: note")]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]
