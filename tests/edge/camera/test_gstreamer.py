"""Runs gst_cases.py (the GStreamer camera tests) in a child interpreter: libgstreamer and torch's ONNX
exporter cannot share one process (see gst_cases.py), and the main suite's process holds torch.

The child's verdict is passed on as it is: a failure fails here; every case passing passes here; cases
the child skipped (no GStreamer bindings, or no Gst introspection data, on this machine) make this test
skip with the child's own reason and counts, after the child's other cases passed."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

CASES = Path(__file__).with_name("gst_cases.py")
ROOT = Path(__file__).resolve().parents[3]


def summary_counts(summary: str) -> dict[str, int]:
    """pytest's last line ("1 passed, 5 skipped in 0.25s") -> {"passed": 1, "skipped": 5}."""
    return {word.rstrip("s") if word.startswith("error") else word: int(n)
            for n, word in re.findall(r"(\d+) (passed|failed|skipped|errors?|xfailed|xpassed)", summary)}


def test_summary_counts_reads_every_outcome():
    assert summary_counts("1 passed, 5 skipped in 0.25s") == {"passed": 1, "skipped": 5}
    assert summary_counts("2 failed, 3 passed, 1 error in 9.1s") == {"failed": 2, "passed": 3, "error": 1}
    assert summary_counts("4 passed, 2 errors in 1.0s") == {"passed": 4, "error": 2}
    assert summary_counts("no tests ran in 0.01s") == {}


def test_gstreamer_cases_in_their_own_process():
    collected = subprocess.run([sys.executable, "-m", "pytest", "-q", "--collect-only", "-p",
                                "no:cacheprovider", str(CASES)], cwd=ROOT, capture_output=True, text=True,
                               timeout=120)
    total = sum(1 for line in collected.stdout.splitlines() if "::" in line)
    assert collected.returncode == 0 and total >= 6, collected.stdout[-3000:] + collected.stderr[-2000:]
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", str(CASES)],
                          cwd=ROOT, capture_output=True, text=True, timeout=240)
    tail = done.stdout[-3000:] + done.stderr[-2000:]
    summary = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    counts = summary_counts(summary)
    assert done.returncode == 0 and not counts.get("failed") and not counts.get("error"), tail
    assert counts.get("passed", 0) + counts.get("skipped", 0) == total, tail  # every case ran or skipped
    if counts.get("skipped"):
        reasons = sorted(set(re.findall(r"SKIPPED \[\d+\] [^:]+:\d+: (.*)", done.stdout)))
        pytest.skip(f"{counts['skipped']} of {total} GStreamer cases skipped in the child "
                    f"({counts.get('passed', 0)} passed): {'; '.join(reasons) or summary}")
