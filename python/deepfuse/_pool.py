"""One driver for the process pools of ``deepfuse convert`` and ``deepfuse synth``.

A job function ``fn(task, emit) -> result`` runs once per task, either in this process (one
worker, or one task) or in spawned worker processes (safe with threads, rayon and HDF5). It
reports progress through ``emit(kind, payload)``, which the driver delivers to ``on_event`` in
the calling process, in order per task, from workers too (through a queue).

Failures: an exception of one of ``recoverable`` types raised by a task goes to
``on_error(task, exc)`` (which may re-raise it to stop the run); any other exception, Ctrl-C or
SIGTERM stops the pool: workers ignore SIGINT and turn SIGTERM into ``SystemExit`` so that
their ``finally`` blocks and context managers (temporary files) unwind before they exit.
"""

from __future__ import annotations

import functools
import logging
import queue as _queue
import signal
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["run_tasks"]

Emit = Callable[[str, Any], None]

_QUEUE: Any = None
_FN: Any = None


def _worker_init(q: Any, fn: Callable[[Any, Emit], Any], level: int) -> None:
    global _QUEUE, _FN
    _QUEUE, _FN = q, fn
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates us

    def _term(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)  # unwinds: writers delete their temporary files

    signal.signal(signal.SIGTERM, _term)


def _worker_run(index: int, task: Any) -> Any:
    def emit(kind: str, payload: Any) -> None:
        _QUEUE.put((index, kind, payload))

    return _FN(task, emit)


def _drain(q: Any, on_event: Callable[[int, str, Any], None], timeout: float) -> None:
    try:
        item = q.get(timeout=timeout)
    except _queue.Empty:
        return
    while True:
        on_event(*item)
        try:
            item = q.get_nowait()
        except _queue.Empty:
            return


def run_tasks(
    fn: Callable[[Any, Emit], Any],
    tasks: Sequence[Any],
    *,
    workers: int = 1,
    on_event: Callable[[Any, str, Any], None] | None = None,
    on_result: Callable[[Any, Any], None] | None = None,
    on_error: Callable[[Any, BaseException], None] | None = None,
    recoverable: tuple[type[BaseException], ...] = (),
    log_level: int | None = None,
) -> None:
    """Run ``fn(task, emit)`` for every task with at most ``workers`` processes.

    on_event(task, kind, payload) : what a task emitted; on_result(task, result) : a finished
    task's return value (worker results arrive in completion order); on_error(task, exc) : a
    task raised one of ``recoverable`` (without on_error it propagates). ``fn`` must be a
    module-level function (pickled by name for spawned workers).
    """
    tasks = list(tasks)
    workers = max(1, min(int(workers), len(tasks)))

    def event(i: int, kind: str, payload: Any) -> None:
        if on_event is not None:
            on_event(tasks[i], kind, payload)

    def failed(task: Any, exc: BaseException) -> None:
        if on_error is None:
            raise exc
        on_error(task, exc)

    if workers == 1:
        for i, task in enumerate(tasks):
            try:
                res = fn(task, functools.partial(event, i))
            except recoverable as exc:
                failed(task, exc)
                continue
            if on_result is not None:
                on_result(task, res)
        return
    _run_pool(fn, tasks, workers, event, on_result, failed, recoverable, log_level)


def _run_pool(
    fn: Callable[[Any, Emit], Any],
    tasks: list[Any],
    workers: int,
    event: Callable[[int, str, Any], None],
    on_result: Callable[[Any, Any], None] | None,
    failed: Callable[[Any, BaseException], None],
    recoverable: tuple[type[BaseException], ...],
    log_level: int | None,
) -> None:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    level = logging.getLogger("deepfuse").getEffectiveLevel() if log_level is None else log_level
    pool = ctx.Pool(workers, initializer=_worker_init, initargs=(q, fn, level))
    try:
        pending = [(i, pool.apply_async(_worker_run, (i, t))) for i, t in enumerate(tasks)]
        while pending:
            _drain(q, event, 0.1)
            still = []
            for i, res in pending:
                if not res.ready():
                    still.append((i, res))
                    continue
                _drain(q, event, 0.0)  # this task's last events come before its result
                try:
                    out = res.get()
                except recoverable as exc:
                    failed(tasks[i], exc)
                    continue
                if on_result is not None:
                    on_result(tasks[i], out)
            pending = still
        _drain(q, event, 0.05)
        pool.close()
        pool.join()
    except BaseException:
        pool.terminate()
        pool.join()
        raise
