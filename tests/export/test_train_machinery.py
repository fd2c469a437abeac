"""The training machinery around the model: samples made ahead in a worker process, the sample-counted
learning-rate schedule, the pause-excluding clock, and the precision read off the CPU's flags."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("torch")


def _same(a, b) -> None:
    assert [s.episode.scene_seed for s in a] == [s.episode.scene_seed for s in b]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.input_ids, y.input_ids)
        np.testing.assert_array_equal(x.pixel_values, y.pixel_values)


@pytest.mark.parametrize("workers", [1, 3])
def test_prefetched_samples_are_the_inline_streams_across_a_stage_change(encoder, curriculum, workers):
    from export.train.data import SampleStream
    from export.train.prefetch import PrefetchedStream

    late = next(s.start for s in curriculum.stages if s.start > 0)  # the second stage's start
    plan = [(2, 0.0), (3, 0.0), (2, late), (1, late), (4, late), (2, 0.0)]  # on to stage 2, and back
    inline = SampleStream(encoder, curriculum, seed=5, position=7)
    with PrefetchedStream(encoder, curriculum, seed=5, position=7, depth=4, workers=workers) as ahead:
        time.sleep(1.0)  # let the worker fill its queue with first-stage samples
        for size, progress in plan:
            _same(ahead.batch(size, progress), inline.batch(size, progress))
            assert ahead.position == inline.position  # what a checkpoint records: taken, not made
    assert {s.episode.settings.n_objects for s in inline.batch(2, late)} != {1}  # the stages differ


def test_several_workers_hand_over_skipped_episodes_in_their_turn(encoder):
    import dataclasses

    from export.train.data import Curriculum, SampleStream, default_settings, sample_at
    from export.train.prefetch import PrefetchedStream

    # Zoomed-in starts: some one-object scenes have no completable target, so positions are skipped.
    base = dataclasses.replace(default_settings(), start_pan=(-30.0, 30.0), start_tilt=(-20.0, 20.0),
                               start_zoom=(200.0, 400.0))
    curriculum = Curriculum(base)
    skipped = [i for i in range(12, 30) if sample_at(encoder, 5, i, curriculum.settings_at(0.0)) is None]
    assert len(skipped) >= 3  # the case this test is for
    inline = SampleStream(encoder, curriculum, seed=5, position=12)
    with PrefetchedStream(encoder, curriculum, seed=5, position=12, depth=6, workers=3) as ahead:
        for size in (1, 4, 2, 3):
            _same(ahead.batch(size, 0.0), inline.batch(size, 0.0))
            assert ahead.position == inline.position
    assert [i for i in skipped if i < inline.position]  # the batches went past skipped positions


@pytest.mark.parametrize(("workers", "killed"), [(1, 0), (2, 1)])
def test_a_dead_data_worker_is_an_error_not_a_hang(encoder, curriculum, workers, killed):
    from export.train.prefetch import DataWorkerError, PrefetchedStream

    stream = PrefetchedStream(encoder, curriculum, seed=0, position=3, depth=2, workers=workers)
    try:
        stream.batch(1, 0.0)
        stream._processes[killed].kill()
        stream._processes[killed].join(10)
        with pytest.raises(DataWorkerError, match=rf"worker {killed} died .* at sample \d+"):
            for _ in range(10):  # what it had queued comes first
                stream.batch(1, 0.0)
    finally:
        stream.close()
    assert not any(p.is_alive() for p in stream._processes)


_ORPHAN = """
import os, signal, sys
from export.tiny import build_tokenizer
from export.train.data import Curriculum, SampleEncoder, default_settings
from export.train.prefetch import PrefetchedStream
if __name__ == "__main__":
    encoder = SampleEncoder(build_tokenizer(), (224, 168))
    stream = PrefetchedStream(encoder, Curriculum(default_settings()), depth=2)
    stream.batch(1, 0.0)
    print(stream._processes[0].pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)  # the training process killed: its worker must not live on
"""


def test_the_worker_ends_when_the_training_process_is_killed(tmp_path):
    script = tmp_path / "orphan.py"
    script.write_text(_ORPHAN)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120,
                          cwd=os.getcwd(), env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert done.returncode == -signal.SIGKILL, done.stderr[-2000:]
    worker = int(done.stdout.split()[0])
    for _ in range(100):  # its poll sees the parent gone within a poll or two (0.5 s each)
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.kill(worker, signal.SIGKILL)
    pytest.fail(f"the data worker {worker} outlived its killed training process by 10 s")


def test_a_sample_schedule_counts_from_where_it_started():
    from export.train.schedule import SampleSchedule, lr_factor

    s = SampleSchedule(start_samples=1000, samples=400)
    assert (s.progress(1000), s.progress(1200), s.progress(1400), s.end) == (0.0, 0.5, 1.0, 1400)
    assert s.progress(900) == 0.0
    assert SampleSchedule.from_dict(s.to_dict()) == s and SampleSchedule.from_dict(None) is None
    assert lr_factor(100, 0.0, 10) == 1.0 and lr_factor(100, 1.0, 10) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        SampleSchedule(0, 0)


def test_the_training_clock_leaves_a_pause_out():
    from export.train.schedule import TrainingClock

    clock = TrainingClock(before=100.0)
    try:
        for _ in range(5):
            time.sleep(0.01)
            clock.tick()
        time.sleep(0.5)  # stopped: a SIGSTOP'd process is continued by SIGCONT, which the clock sees
        os.kill(os.getpid(), signal.SIGCONT)
        clock.tick()
    finally:
        clock.close()
    assert clock.paused_s >= 0.4
    assert clock.sitting < 0.3 and clock.total == pytest.approx(100.0 + clock.sitting)
    assert signal.getsignal(signal.SIGCONT) is not clock._continued  # handed back


@pytest.mark.parametrize("flags, device, want", [({"avx2", "avx512f"}, "cpu", "fp32"),
                                                 ({"avx2", "avx512_bf16"}, "cpu", "bf16"),
                                                 ({"amx_bf16", "amx_tile"}, "cpu", "bf16"),
                                                 (set(), "cpu", "fp32")])
def test_auto_precision_is_read_off_the_cpus_flags(flags, device, want):
    from export.train.precision import resolve_precision

    got, why = resolve_precision("auto", device, flags)
    assert got == want and why
    assert resolve_precision("fp32", device, {"avx512_bf16"})[0] == "fp32"
    slow = resolve_precision("bf16", device, {"avx2"})
    assert slow[0] == "bf16" and "emulated" in slow[1]
    with pytest.raises(ValueError, match="unknown"):
        resolve_precision("fp16", device, flags)


def test_a_sittings_cpu_line_names_the_model_and_the_flags_that_matter(tmp_path):
    from export.train.precision import cpu_name

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Test EPYC 9B14\nflags\t\t: fpu sse2 avx2 avx512f "
                    "avx512_bf16 fma\n")
    assert cpu_name(str(info)) == "Test EPYC 9B14 (avx2, avx512f, avx512_bf16)"
    info.write_text("model name\t: Old Xeon\nflags\t\t: fpu sse2 sse4_2\n")
    assert cpu_name(str(info)) == "Old Xeon (no AVX2)"

