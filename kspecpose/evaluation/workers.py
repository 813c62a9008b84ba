"""Several processes estimating one split into an :class:`~kspecpose.evaluation.journal.EstimateJournal`.

On a 2-core CPU two processes of one thread each pose about 1.8x as many objects per second as one process of two
threads (BENCHMARKS.md, "Threads and processes"): much of the training-free cascade is small tensor work that a
second thread does not speed up. ``kspecpose evaluate workers=N`` starts N such processes; each takes the next image
that no process has taken (busy images take minutes, empty ones seconds), estimates it and writes it to the journal,
and the parent scores the journal when all are done.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from collections.abc import Callable, Iterable
from typing import Any

from tqdm.auto import tqdm

# Each worker's thread count, set before it starts (torch reads them when it loads).
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class WorkerError(RuntimeError):
    """A worker of :func:`run_workers` failed; the images estimated so far are kept in the journal."""


def image_queue(queue: Any) -> Iterable[int]:
    """The image indices a worker takes from ``queue``, up to its ``None`` (one per worker, after the indices)."""
    return iter(queue.get, None)


def run_workers(
    entry: Callable[..., None], payload: Any, journal: Any, indices: list[int], workers: int, threads: int = 1,
    progress: bool = True, poll_s: float = 1.0,
) -> None:
    """Runs ``entry(payload, queue, threads)`` in ``workers`` spawned processes until they have taken every index.

    Args:
        entry: a module-level function (spawned processes import it): it takes indices from
            ``image_queue(queue)``, estimates each and writes it to the journal.
        payload: what ``entry`` needs to build its estimator (plain, picklable values).
        journal: the :class:`~kspecpose.evaluation.journal.EstimateJournal` the workers write (for the progress bar).
        indices: the image indices to estimate (those not in the journal yet).
        workers: the number of processes, >= 1; threads: torch threads in each.

    Raises:
        WorkerError: a worker failed (its own traceback is on stderr); the images finished so far stay in the
            journal, so the same command resumes from them.
    """
    if workers < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    for i in indices:
        queue.put(int(i))
    for _ in range(workers):
        queue.put(None)
    wanted = set(int(i) for i in indices)
    saved = {k: os.environ.get(k) for k in THREAD_VARIABLES}
    os.environ.update({k: str(int(threads)) for k in THREAD_VARIABLES})
    procs = []
    try:
        for r in range(workers):
            # Daemons: a parent that exits (an error, Ctrl-C) takes its workers with it.
            p = ctx.Process(target=_run_entry, args=(entry, payload, queue, int(threads)), name=f"kspecpose-evaluate-{r}", daemon=True)
            p.start()
            procs.append(p)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    bar = tqdm(total=len(wanted), desc=f"estimate ({workers} workers)", unit="image", disable=not progress)
    try:
        while any(p.is_alive() for p in procs):
            time.sleep(poll_s)
            bar.update(len(wanted.intersection(journal.done())) - bar.n)
        bar.update(len(wanted.intersection(journal.done())) - bar.n)
    except BaseException:
        for p in procs:
            p.terminate()
        raise
    finally:
        bar.close()
        for p in procs:
            p.join()
        # Indices no worker took (the workers failed) must not keep the parent's feeder thread waiting at exit.
        queue.cancel_join_thread()
        queue.close()
    failed = [f"{p.name} (exit code {p.exitcode})" for p in procs if p.exitcode != 0]
    if failed:
        done = len(wanted.intersection(journal.done()))
        raise WorkerError(f"{', '.join(failed)} failed; the {done} images estimated so far are kept in {journal.folder}: "
                           "run the same command again to resume from them")


def _run_entry(entry: Callable[..., Any], payload: Any, queue: Any, threads: int) -> None:
    # Ctrl-C reaches the whole process group: the parent stops the workers and says how to resume, so a worker
    # leaves SIGINT to it instead of printing a traceback of its own.
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    entry(payload, queue, threads)


__all__ = ["THREAD_VARIABLES", "WorkerError", "image_queue", "run_workers"]
