"""Runs gst_cases.py (the GStreamer camera tests) in a child interpreter: libgstreamer and torch's ONNX
exporter cannot share one process (see gst_cases.py), and the main suite's process holds torch."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

CASES = Path(__file__).with_name("gst_cases.py")
ROOT = Path(__file__).resolve().parents[3]


def test_gstreamer_cases_in_their_own_process():
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", str(CASES)],
                          cwd=ROOT, capture_output=True, text=True, timeout=240)
    tail = done.stdout[-3000:] + done.stderr[-2000:]
    summary = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    if done.returncode == 0 and " passed" not in summary and "skipped" in summary:
        reason = re.search(r"SKIPPED \[\d+\] [^:]+:\d+: (.*)", done.stdout)
        pytest.skip(reason.group(1) if reason else summary)
    assert done.returncode == 0, tail
    assert re.search(r"\b[5-9] passed|\b\d\d passed", summary), tail
