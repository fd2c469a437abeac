"""Training samples made ahead in a worker process, so the training process never waits for data.

`PrefetchedStream` is a drop-in for `export.train.data.SampleStream`: the same samples in the same order
(sample `position` is episode `position` of run `seed`), made by a `SampleStream` in a child process and
handed over through a bounded queue. Rendering and preprocessing a 640x480 frame costs about 15 ms of one
core (a fifth of a batch-16 step at one fp32 thread on an AMD EPYC), so on a 2-core machine the worker
takes the second core while the training process keeps the first.

`position` is the data position after the last sample the training process *took*, not after what the
worker has made ahead: a checkpoint records it, and a resumed run (inline or prefetched) continues with
exactly the next sample. Every sample is made with the curriculum stage the training process asks for
when it takes it (`batch`'s `progress`), as `SampleStream` would: when the stage changes, what the worker
made ahead is dropped and it starts again, at the position taken so far, under the new stage (a
"generation"), so the samples are the inline stream's exactly, whatever the timing.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_module
import signal
from typing import Any

from export.train.data import Curriculum, Sample, SampleEncoder, SampleStream

_POLL_S = 0.5  # how often a blocked side looks whether the other one is still there


class DataWorkerError(RuntimeError):
    """The data worker failed (its exception's text) or died."""


def _work(encoder: SampleEncoder, curriculum: Curriculum, seed: int, plan: Any, lock: Any,
          out: Any, stop: Any, parent: int) -> None:
    """The worker: one sample at a time into `out` as (generation, sample, position after it), until
    `stop`; `plan` is [generation, start position, progress], which the training process changes."""
    # Ctrl-C reaches the whole process group; the training process decides when to stop, and stops us.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import cv2

        cv2.setNumThreads(1)  # one core: OpenCV's own thread pool would take the training process's too
    except ImportError:  # pragma: no cover - OpenCV is a core dependency
        pass

    def current() -> tuple[int, int, float]:
        with lock:
            return int(plan[0]), int(plan[1]), float(plan[2])

    generation, position, progress = current()
    stream = SampleStream(encoder, curriculum, seed=seed, position=position)
    failed = None
    try:
        while not stop.is_set():
            latest = current()
            if latest[0] != generation:  # a new stage: start again where the training process is
                generation, position, progress = latest
                stream = SampleStream(encoder, curriculum, seed=seed, position=position)
            item = (generation, stream.batch(1, progress)[0], stream.position)
            while not stop.is_set() and current()[0] == generation:
                if os.getppid() != parent:  # the training process is gone (SIGKILL): nobody will read
                    out.cancel_join_thread()  # exit without waiting for a pipe nobody empties
                    return
                try:
                    out.put(item, timeout=_POLL_S)
                    break
                except queue_module.Full:
                    continue
    except Exception as exc:  # any failure: handed to the training process, which raises it
        failed = f"{type(exc).__name__}: {exc}"
    if failed is not None:
        out.put((generation, None, failed))
        out.close()
        out.join_thread()  # delivered before we exit: the training process is waiting for it
    else:
        out.cancel_join_thread()  # exit without flushing what nobody will read


class PrefetchedStream:
    """`SampleStream`'s samples, made `depth` ahead by a worker process (`close()` ends it)."""

    def __init__(self, encoder: SampleEncoder, curriculum: Curriculum, seed: int = 0, position: int = 0,
                 depth: int = 48):
        if curriculum.base.split != "train":  # the same check as SampleStream's, before a process starts
            raise ValueError(f"training samples must come from the train split, not "
                             f"{curriculum.base.split!r}")
        self.position = position
        self._curriculum = curriculum
        self._generation, self._stage = 0, curriculum.stage_at(0.0)
        # spawn, not fork: the training process has torch's thread pools, which a fork would copy broken.
        context = mp.get_context("spawn")
        self._lock = context.Lock()
        self._plan = context.Array("d", [0.0, float(position), 0.0], lock=False)  # guarded by _lock
        self._queue = context.Queue(maxsize=depth)
        self._stop = context.Event()
        self._process = context.Process(
            target=_work, name="eyevla-train-data", daemon=True,
            args=(encoder, curriculum, seed, self._plan, self._lock, self._queue, self._stop, os.getpid()))
        self._process.start()

    def batch(self, size: int, progress: float) -> list[Sample]:
        """The next `size` samples, made under the curriculum stage at `progress` (0..1)."""
        stage = self._curriculum.stage_at(progress)
        if stage != self._stage:  # what was made ahead has the old stage's settings: make it again
            self._stage, self._generation = stage, self._generation + 1
            with self._lock:
                self._plan[:] = [float(self._generation), float(self.position), progress]
        out = []
        while len(out) < size:
            sample, after = self._take()
            out.append(sample)
            self.position = after
        return out

    def _take(self) -> tuple[Sample, int]:
        while True:
            try:
                generation, sample, after = self._queue.get(timeout=_POLL_S)
            except queue_module.Empty:
                if not self._process.is_alive():
                    raise DataWorkerError(f"the data worker died (exit code {self._process.exitcode}) at "
                                          f"sample {self.position}") from None
                continue
            if sample is None:
                raise DataWorkerError(f"the data worker failed at sample {self.position}: {after}")
            if generation == self._generation:
                return sample, after
            # made ahead under the previous stage: dropped

    def close(self) -> None:
        """Stop the worker and wait for it (what it made ahead is dropped: `position` stays exact)."""
        self._stop.set()
        try:
            while True:  # empty the queue, so the worker is not blocked in put() and its feeder can exit
                self._queue.get_nowait()
        except (queue_module.Empty, OSError, ValueError):
            pass
        self._process.join(timeout=10)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=5)
        self._queue.close()
        self._queue.cancel_join_thread()

    def __enter__(self) -> PrefetchedStream:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
