"""What the command-line tests share: train.py in a subprocess, its one-line errors, a tiny run's flags."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--env", "lqr", "--explore", "param", "--batches", "1", "--no-progress"]


def run_cli(*argv: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python train.py ARGV`` from the repository root; its exit code and output."""
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *argv], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def one_line_error(proc: subprocess.CompletedProcess, code: int = 2) -> str:
    """The process exited with ``code`` and said one line on stderr, no traceback; that line."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, proc.stderr
    return lines[0]
