"""Training samples made ahead in worker processes, so the training process never waits for data.

`PrefetchedStream` is a drop-in for `export.train.data.SampleStream`: the same samples in the same order
(sample `position` is episode `position` of run `seed`), made by `workers` child processes and handed over
through one bounded queue each. Worker k of n makes the positions start + k, start + k + n, ... (a skipped
episode is handed over as None, so every position arrives), and the training process takes them in order,
each from the worker whose turn it is. Rendering and preprocessing a 640x480 frame costs about 15 ms of one
core, so on a 2-core machine one worker takes the second core while the training process keeps the first;
a machine with more cores (a GPU box) feeds a faster step with more workers.

`position` is the data position after the last sample the training process *took*, not after what the
workers have made ahead: a checkpoint records it, and a resumed run (inline or prefetched, with any number
of workers) continues with exactly the next sample. Every sample is made with the curriculum stage the
training process asks for when it takes it (`batch`'s `progress`), as `SampleStream` would: when the stage
changes, what the workers made ahead is dropped and they start again, at the position taken so far, under
the new stage (a "generation"), so the samples are the inline stream's exactly, whatever the timing.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_module
import signal
from typing import Any

from export.train.data import Curriculum, Sample, SampleEncoder, sample_at

_POLL_S = 0.5  # how often a blocked side looks whether the other one is still there


class DataWorkerError(RuntimeError):
    """The data worker failed (its exception's text) or died."""


def _work(encoder: SampleEncoder, curriculum: Curriculum, seed: int, index: int, count: int, plan: Any,
          lock: Any, out: Any, stop: Any, parent: int) -> None:
    """Worker `index` of `count`: its positions one at a time into `out` as (generation, position, sample or
    None where that episode is skipped, None), until `stop`; a failure as (generation, position, None, its
    text). `plan` is [generation, start position, progress], which the training process changes."""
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

    generation, position, failed = -1, 0, None
    settings = None
    try:
        while not stop.is_set():
            latest = current()
            if latest[0] != generation:  # a new stage: start again where the training process is
                generation, position = latest[0], latest[1] + index
                settings = curriculum.settings_at(latest[2])
            item = (generation, position, sample_at(encoder, seed, position, settings), None)
            while not stop.is_set() and current()[0] == generation:
                if os.getppid() != parent:  # the training process is gone (SIGKILL): nobody will read
                    out.cancel_join_thread()  # exit without waiting for a pipe nobody empties
                    return
                try:
                    out.put(item, timeout=_POLL_S)
                    break
                except queue_module.Full:
                    continue
            position += count
    except Exception as exc:  # any failure: handed to the training process, which raises it
        failed = f"{type(exc).__name__}: {exc}"
    if failed is not None:
        out.put((generation, position, None, failed))
        out.close()
        out.join_thread()  # delivered before we exit: the training process is waiting for it
    else:
        out.cancel_join_thread()  # exit without flushing what nobody will read


class PrefetchedStream:
    """`SampleStream`'s samples, made about `depth` ahead by `workers` processes (`close()` ends them)."""

    def __init__(self, encoder: SampleEncoder, curriculum: Curriculum, seed: int = 0, position: int = 0,
                 depth: int = 48, workers: int = 1):
        if curriculum.base.split != "train":  # the same check as SampleStream's, before a process starts
            raise ValueError(f"training samples must come from the train split, not "
                             f"{curriculum.base.split!r}")
        if workers < 1:
            raise ValueError(f"workers = {workers} must be >= 1 (0 workers: SampleStream, inline)")
        self.position = position
        self._curriculum = curriculum
        self._generation, self._stage, self._start = 0, curriculum.stage_at(0.0), position
        # spawn, not fork: the training process has torch's thread pools, which a fork would copy broken.
        context = mp.get_context("spawn")
        self._lock = context.Lock()
        self._plan = context.Array("d", [0.0, float(position), 0.0], lock=False)  # guarded by _lock
        self._stop = context.Event()
        self._queues = [context.Queue(maxsize=max(2, depth // workers)) for _ in range(workers)]
        self._processes = [
            context.Process(target=_work, name=f"eyevla-train-data-{k}", daemon=True,
                            args=(encoder, curriculum, seed, k, workers, self._plan, self._lock, queue,
                                  self._stop, os.getpid()))
            for k, queue in enumerate(self._queues)]
        for process in self._processes:
            process.start()
        # Only the workers write: with our copy of each pipe's write end closed, a worker that dies (even
        # killed in the middle of handing over a sample) leaves an end-of-file to read, never a hang.
        for queue in self._queues:
            queue._writer.close()

    def batch(self, size: int, progress: float) -> list[Sample]:
        """The next `size` samples, made under the curriculum stage at `progress` (0..1)."""
        stage = self._curriculum.stage_at(progress)
        if stage != self._stage:  # what was made ahead has the old stage's settings: make it again
            self._stage, self._generation, self._start = stage, self._generation + 1, self.position
            with self._lock:
                self._plan[:] = [float(self._generation), float(self.position), progress]
        out: list[Sample] = []
        while len(out) < size:
            sample = self._take()
            self.position += 1
            if sample is not None:
                out.append(sample)
        return out

    def _take(self) -> Sample | None:
        """The sample at `position` (None: that episode is skipped), from the worker whose turn it is."""
        k = (self.position - self._start) % len(self._processes)
        queue, process = self._queues[k], self._processes[k]
        while True:
            try:
                generation, position, sample, failed = queue.get(timeout=_POLL_S)
            except queue_module.Empty:
                if not process.is_alive():
                    raise DataWorkerError(f"data worker {k} died (exit code {process.exitcode}) at sample "
                                          f"{self.position}") from None
                continue
            except (EOFError, OSError):  # its pipe ended, between samples or in one: it died
                process.join(5)
                raise DataWorkerError(f"data worker {k} died (exit code {process.exitcode}) at sample "
                                      f"{self.position}") from None
            if failed is not None:
                raise DataWorkerError(f"data worker {k} failed at sample {position}: {failed}")
            if generation == self._generation:
                if position != self.position:  # a worker out of its turn: never hand over a wrong sample
                    raise DataWorkerError(f"data worker {k} handed over sample {position} where "
                                          f"{self.position} was due")
                return sample
            # made ahead under the previous stage: dropped

    def close(self) -> None:
        """Stop the workers and wait for them (what they made ahead is dropped: `position` stays exact)."""
        self._stop.set()
        for queue in self._queues:
            try:
                while True:  # empty it, so its worker is not blocked in put() and its feeder can exit
                    queue.get_nowait()
            except (queue_module.Empty, EOFError, OSError, ValueError):  # empty, or its worker is gone
                pass
        for process in self._processes:
            process.join(timeout=10)
            if process.is_alive():
                process.terminate()
                process.join(timeout=5)
        for queue in self._queues:
            queue.close()
            queue.cancel_join_thread()

    def __enter__(self) -> PrefetchedStream:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
