"""Helpers of the tests that run ``python -m t2s`` in a subprocess and signal it."""
from __future__ import annotations

import os
import shlex
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}


def wait_for(cond, proc, what: str, timeout: float = 180) -> None:
    """Poll ``cond()`` while ``proc`` runs; fail with its output if it never holds."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if cond():
            return
        time.sleep(0.02)
    if proc.poll() is None:
        proc.kill()
    out, err = proc.communicate(timeout=60)
    pytest.fail(f"{what} never happened (rc {proc.returncode}): {out[-1500:]} {err[-1500:]}")


def local_command(line: str) -> list:
    """A printed ``python -m t2s ...`` command, run with this interpreter."""
    words = shlex.split(line)
    assert words[:3] == ["python", "-m", "t2s"], line
    return [sys.executable] + words[1:]


def one_error_line(capsys) -> str:
    """The one ``error: ...`` line a refused command printed on stderr (no traceback)."""
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), cap.err
    return lines[0]
