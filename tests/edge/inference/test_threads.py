"""threads = 0 (auto): one thread for a small decoder, every physical core for a large one."""

from __future__ import annotations

import logging

from edge.inference import threads as t
from edge.inference.reference import reference_bundle_dir
from edge.inference.runtime import Runtime

SMT_4 = "".join(f"processor\t: {i}\nphysical id\t: 0\ncore id\t\t: {i % 2}\n\n" for i in range(4))


def test_physical_cores_count_smt_siblings_once(tmp_path, monkeypatch):
    info = tmp_path / "cpuinfo"
    info.write_text(SMT_4)
    monkeypatch.setattr(t.os, "sched_getaffinity", lambda _pid: {0, 1, 2, 3})
    assert t.physical_cores(info) == 2
    monkeypatch.setattr(t.os, "sched_getaffinity", lambda _pid: {0, 2})  # pinned to one core's siblings
    assert t.physical_cores(info) == 1
    assert t.physical_cores(tmp_path / "missing") == 2  # no topology: every allowed logical CPU


def test_a_small_bundle_gets_one_thread_and_a_large_one_every_core(tmp_path, monkeypatch):
    assert t.auto_threads(reference_bundle_dir())[0] == 1
    big = tmp_path / "big"
    big.mkdir()
    with open(big / "decoder.onnx.data", "wb") as f:
        f.truncate(t.LARGE_DECODER_BYTES + 1)  # sparse: no disk used
    monkeypatch.setattr(t, "physical_cores", lambda: 6)
    assert t.auto_threads(big) == (6, "auto: decoder 0.3 GiB, 6 physical cores")


def test_the_runtime_states_its_thread_choice(caplog):
    # Listen on the layer's own logger: a daemon test earlier in the session may have set up the
    # daemon's logging, which stops the `eyevla` tree propagating to the root (caplog's handler).
    logger = logging.getLogger("eyevla.inference")
    logger.addHandler(caplog.handler)
    caplog.set_level(logging.INFO, logger="eyevla.inference")
    try:
        rt = Runtime.load(reference_bundle_dir(), threads=0)
    finally:
        logger.removeHandler(caplog.handler)
    assert rt.threads == 1 and rt.threads_why.startswith("auto:")
    assert "threads=1" in caplog.text and "event=providers" in caplog.text
    assert Runtime.load(reference_bundle_dir(), threads=2).threads_why == "given"
