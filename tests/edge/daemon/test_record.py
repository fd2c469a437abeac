"""`run --record`: a real daemon on the mock firmware and the virtual camera records its looks to MCAP,
read back with the mcap library's reader; a kill -9 mid-run; the disk caps and the free-disk floor.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap", reason="the `record` extra")

from mcap.reader import make_reader

from edge.cli.run import assemble
from edge.daemon.api import ApiClient
from edge.daemon.config import load_config
from edge.daemon.record import LookToRecord, RecordCaps, Recorder
from edge.daemon.record_format import CHANNELS, read_recording, recordings_in
from edge.inference.reference import resolve_bundle

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[3]
CAMERA = "sim:generate?seed=1"
INSTRUCTIONS = ["Where is the red cup?", "Find the book.", "What is the brand of the pen?"]


def make_daemon(record_dir: Path, **overrides):
    config = load_config(None, {
        "port": "sim://?fast=1", "camera": CAMERA, "bundle": "reference", "listen": "127.0.0.1:0",
        "start_pose": "home", "settle_ms": 0.0, "threads": 1, "max_looks": 1,  # one look per request
        "record": str(record_dir), **overrides,
    }, default_path=Path("/nonexistent/edge.toml"))
    return assemble(config)


def test_a_daemon_records_every_look_in_foxglove_schemas(tmp_path):
    t_start = time.time_ns()
    daemon = make_daemon(tmp_path / "rec")
    client = ApiClient(daemon.server.address, timeout_s=60)
    answers = []
    try:
        answers.append(client.look(INSTRUCTIONS[0]))
        answers.append(client.look(INSTRUCTIONS[1], execute=False))
        answers.append(client.look(INSTRUCTIONS[2]))
    finally:
        daemon.stop()
    t_end = time.time_ns()
    files = recordings_in([tmp_path / "rec"])
    assert len(files) == 1

    # the library's own indexed reader: the file has its summary, every channel and schema
    with open(files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    assert {t: s.name for t, s in topics.items()} == CHANNELS
    for schema in topics.values():
        assert schema.encoding == "jsonschema" and json.loads(schema.data)["title"] == schema.name
    assert all(ch.message_encoding == "json" for ch in summary.channels.values())
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert counts == {"/camera/before": 3, "/camera/before/annotations": 3, "/camera/after": 2,
                      "/mount/pose": 5, "/eyevla/look": 3, "/eyevla/log": 3}

    rec = read_recording(files[0])
    assert not rec.truncated and rec.error is None
    looks = list(rec.looks())
    assert [look.look_id for look in looks] == [a["look_id"] for a in answers]
    manifest = Path(resolve_bundle("reference")) / "manifest.json"
    times = []
    for look, answer in zip(looks, answers, strict=True):
        d = look.data
        assert d["instruction"] == answer["instruction"]
        assert d["decision"]["bbox"] == answer["decision"]["bbox"]
        assert d["decision"]["tokens"] == answer["decision"]["tokens"]
        for key in ("start_pose", "final_pose"):  # the API rounds its answer to 6 digits
            assert d[key] == pytest.approx(answer[key], abs=1e-6)
        assert d["bundle"]["sha256"] == hashlib.sha256(manifest.read_bytes()).hexdigest()
        assert set(d["timings_ms"]) >= {"frame", "decide", "total"}
        before = look.before_bgr()
        assert look.before_format == "png" and list(before.shape[1::-1]) == d["frame_size"] == [640, 480]
        # the box drawn over the before frame, in its pixels, at its time
        ann = look.annotations
        (loop,) = ann["points"]
        x1, y1, x2, y2 = answer["decision"]["bbox"]
        assert loop["type"] == 2 and [(p["x"], p["y"]) for p in loop["points"]] == [
            (x1, y1), (x2, y1), (x2, y2), (x1, y2)]
        assert ann["texts"][0]["text"] == answer["instruction"]
        assert t_start <= d["before_ns"] <= t_end
        if answer["executed"]:
            assert d["before_ns"] < d["after_ns"] <= t_end
            assert look.after_bgr().shape == before.shape
        else:
            assert d["after_ns"] is None and look.after is None
        times.append(d["before_ns"])
    assert times == sorted(times)
    image_times = {t for t, m in rec.topic("/camera/before")}
    assert image_times == set(times)
    for t, ann in rec.topic("/camera/before/annotations"):  # Foxglove pairs them by timestamp
        assert ann["points"][0]["timestamp"] == {"sec": t // 10**9, "nsec": t % 10**9}
    poses = rec.topic("/mount/pose")
    assert poses[0][1]["parent_frame_id"] == "mount" and poses[0][1]["child_frame_id"] == "camera"


def _wait_for_looks(directory: Path, n: int, proc: subprocess.Popen, timeout_s: float = 120.0) -> Path:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        files = recordings_in([directory])
        if files and len(list(read_recording(files[-1]).looks())) >= n:
            return files[-1]
        time.sleep(0.2)
    raise AssertionError(f"{n} looks were not recorded in {timeout_s} s")


def test_a_kill_9_keeps_every_complete_look(tmp_path):
    rec_dir = tmp_path / "rec"
    proc = subprocess.Popen(
        [sys.executable, "-m", "edge.cli", "run", "--port", "sim://?fast=1", "--camera", CAMERA,
         "--bundle", "reference", "--listen", "127.0.0.1:0", "--threads", "1", "--settle-ms", "0",
         "--start-pose", "home", "--max-looks", "1", "--record", str(rec_dir)],
        cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        address = None
        for line in proc.stderr:  # the daemon logs `event=ready listen=HOST:PORT`
            if "event=ready" in line:
                address = line.split("listen=")[1].split()[0]
                break
        assert address, "the daemon never became ready"
        client = ApiClient(address, timeout_s=60)
        ids = [client.look(text)["look_id"] for text in INSTRUCTIONS[:2]]
        path = _wait_for_looks(rec_dir, 2, proc)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    rec = read_recording(path)
    assert rec.truncated  # no footer: the process never closed the file
    assert [look.look_id for look in rec.looks()] == ids
    # and a power cut in the middle of the second look's chunk keeps the first look
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 20_000])
    rec = read_recording(cut)
    assert rec.truncated and rec.error
    assert [look.look_id for look in rec.looks()] == ids[:1]
    assert next(rec.looks()).before_bgr() is not None


def _look(rng: np.random.Generator, i: int) -> LookToRecord:
    frame = rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)  # noise: PNG cannot shrink it
    answer = {"id": i, "instruction": f"look {i}", "decision": {"bbox": [1.0, 2.0, 30.0, 40.0],
                                                                "action": {"pan_deg": 1.0}},
              "start_pose": {"pan_deg": 0.0, "tilt_deg": 0.0, "zoom_units": 0.0},
              "final_pose": {"pan_deg": 1.0, "tilt_deg": 0.0, "zoom_units": 0.0}, "executed": True}
    return LookToRecord(answer, frame, frame, None, 10**18 + i * 10**6, 10**18 + i * 10**6 + 1, None)


def test_a_tiny_cap_rotates_files_and_is_never_exceeded(tmp_path):
    rng = np.random.default_rng(0)
    one_look = 2 * (96 * 128 * 3) * 4 // 3  # two noise frames, base64: ~98 kB
    caps = RecordCaps(max_bytes=4 * one_look, file_bytes=2 * one_look, file_s=3600, min_free_bytes=0)
    recorder = Recorder(tmp_path, caps, disk_free=lambda p: 10**12)
    written = []
    try:
        for i in range(12):
            written.append(recorder.submit(_look(rng, i)))
            assert recorder.wait_idle()
            sizes = [p.stat().st_size for p in recordings_in([tmp_path])]
            assert sum(sizes) <= caps.max_bytes and max(sizes) <= caps.file_bytes
    finally:
        recorder.close()
    files = recordings_in([tmp_path])
    sizes = [p.stat().st_size for p in files]
    assert sum(sizes) <= caps.max_bytes and max(sizes) <= caps.file_bytes
    assert recorder.written == 12 and recorder.dropped == 0
    kept = [look.look_id for p in files for look in read_recording(p).looks()]
    assert 2 <= len(kept) < 12 and kept == written[-len(kept):]  # the oldest went first
    assert all(not read_recording(p).truncated for p in files)


def test_the_free_disk_floor_pauses_recording_and_it_resumes(tmp_path, caplog):
    free = [100]
    recorder = Recorder(tmp_path, RecordCaps(min_free_bytes=10**9), disk_free=lambda p: free[0])
    rng = np.random.default_rng(1)
    try:
        recorder.submit(_look(rng, 0))
        recorder.submit(_look(rng, 1))
        assert recorder.wait_idle()
        assert recorder.paused and recorder.written == 0 and recorder.dropped == 2
        assert recordings_in([tmp_path]) == []
        free[0] = 10**12
        third = recorder.submit(_look(rng, 2))
        assert recorder.wait_idle()
        assert recorder.paused is None and recorder.written == 1
    finally:
        recorder.close()
    (path,) = recordings_in([tmp_path])
    assert [look.look_id for look in read_recording(path).looks()] == [third]


def test_record_without_the_extra_says_which_to_install(tmp_path):
    code = ("import sys; sys.modules['mcap'] = None; sys.modules['mcap.writer'] = None\n"
            "from edge.cli.main import main\n"
            f"main(['run', '--port', 'sim://?fast=1', '--camera', '{CAMERA}', '--bundle', 'reference', "
            f"'--record', {str(tmp_path)!r}])\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1
    errors = [line for line in out.stderr.splitlines() if line.startswith("Error:")]
    assert errors == ["Error: recording needs the `record` extra: pip install 'eyevla-edge[record]' "
                      "(mcap)"]

