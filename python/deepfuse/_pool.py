"""One driver for the process pools of ``deepfuse convert`` and ``deepfuse synth``.

A job function ``fn(task, emit) -> result`` runs once per task, either in this process (one
worker, or one task) or in spawned worker processes (safe with threads, rayon and HDF5). It
reports progress through ``emit(kind, payload)``, which the driver delivers to ``on_event`` in
the calling process, in order per task, from workers too, and all of a task's events before its
result (each worker sends both through one pipe, in the order they happen).

Failures: an exception of one of ``recoverable`` types raised by a task goes to
``on_error(task, exc)`` (which may re-raise it to stop the run); any other exception, Ctrl-C or
SIGTERM stops the pool: workers ignore SIGINT and turn SIGTERM into ``SystemExit`` so that
their ``finally`` blocks and context managers (temporary files) unwind before they exit; a
worker still there :data:`TERM_GRACE_S` seconds later is killed, so stopping never waits
forever (a ``multiprocessing.Pool`` could: its workers share a lock that a terminated worker, or
the pool itself, may keep). A worker that dies on its own (killed by the out-of-memory killer, a
crash in native code, a failed start) stops the run with :class:`WorkerDiedError` naming the task
it was running, instead of waiting forever for that task's result. A worker whose parent is gone
(killed, even with SIGKILL) unwinds the same way within a second, instead of finishing its task
as an orphan.
"""

from __future__ import annotations

import functools
import logging
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from .errors import DeepfuseError

__all__ = ["run_tasks", "WorkerDiedError", "TERM_GRACE_S"]

log = logging.getLogger(__name__)

Emit = Callable[[str, Any], None]

#: Messages read from one worker before the others get their turn.
_BATCH = 256
#: Seconds stopped workers get to unwind (SIGTERM: ``finally`` blocks, temporary files) before
#: they are killed.
TERM_GRACE_S = 10.0


class WorkerDiedError(DeepfuseError, BrokenProcessPool):
    """A worker process of :func:`run_tasks` ended while the run needed it (a signal such as
    SIGKILL from the out-of-memory killer, a crash, a failed start): the message names the task
    it was running and how the process ended; the run is stopped."""


# ------------------------------------------------------------------------------------------
# worker side
# ------------------------------------------------------------------------------------------


def _worker_main(conn: Any, fn: Callable[[Any, Emit], Any], level: int) -> None:
    """A spawned worker: run the tasks received on ``conn`` (``(index, task)``; None or the end of
    the pipe: exit), sending ``("event", i, kind, payload)`` and then ``("result", i, value)`` or
    ``("error", i, exc)`` back through it."""
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us

    def _term(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)  # unwinds: writers delete their temporary files

    signal.signal(signal.SIGTERM, _term)
    _watch_parent()
    lock = threading.Lock()  # one message at a time, should a task emit from several threads

    def send(msg: tuple) -> None:
        with lock:
            conn.send(msg)

    send(("ready", None))  # started: a death from now on is not a failed start
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent closed the pipe (or is gone)
            return
        if msg is None:
            return
        index, task = msg

        def emit(kind: str, payload: Any, _i: int = index) -> None:
            send(("event", _i, kind, payload))

        try:
            value = fn(task, emit)
        except Exception as exc:
            _send_error(send, index, exc)
            continue
        try:
            send(("result", index, value))
        except Exception as exc:  # the result does not pickle
            _send_error(
                send, index, RuntimeError(f"the task's result cannot be sent back ({type(exc).__name__}: {exc})")
            )


def _send_error(send: Callable[[tuple], None], index: int, exc: BaseException) -> None:
    """Send ``exc`` (with its traceback as text: ``__cause__`` in the parent), or a RuntimeError
    that describes it where it does not pickle."""
    from multiprocessing.pool import ExceptionWithTraceback  # type: ignore[attr-defined]  # not in typeshed

    try:
        send(("error", index, ExceptionWithTraceback(exc, exc.__traceback__)))
    except Exception:
        text = RuntimeError(f"{type(exc).__name__}: {exc} (the exception itself cannot be sent back)")
        send(("error", index, ExceptionWithTraceback(text, exc.__traceback__)))


def _watch_parent() -> None:
    """In a worker: a thread that waits until the parent process is gone (its sentinel closes,
    or this process is adopted by another), then sends SIGTERM to this process's main thread,
    which unwinds the task as the parent's own stop does."""
    import multiprocessing as mp

    parent = mp.parent_process()
    if parent is None:  # pragma: no cover - always set in a spawned worker
        return
    main = threading.main_thread().ident

    def watch(sentinel: int, ppid: int | None) -> None:
        from multiprocessing.connection import wait

        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})  # delivered to the main thread, not here
        while not wait([sentinel], timeout=1.0) and os.getppid() == ppid:
            pass
        if main is not None:
            signal.pthread_kill(main, signal.SIGTERM)

    threading.Thread(target=watch, args=(parent.sentinel, parent.pid), name="deepfuse-parent-watch",
                     daemon=True).start()  # fmt: skip


# ------------------------------------------------------------------------------------------
# parent side
# ------------------------------------------------------------------------------------------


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
    describe: Callable[[Any], str] | None = None,
) -> None:
    """Run ``fn(task, emit)`` for every task with at most ``workers`` processes.

    on_event(task, kind, payload) : what a task emitted; on_result(task, result) : a finished
    task's return value (worker results arrive in completion order, each after all of its
    task's events); on_error(task, exc) : a task raised one of ``recoverable`` (without on_error
    it propagates). ``fn`` must be a module-level function (pickled by name for spawned
    workers). describe(task) : how :class:`WorkerDiedError` names a task (default ``task i of n``).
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
    level = logging.getLogger("deepfuse").getEffectiveLevel() if log_level is None else log_level
    _Pool(fn, tasks, workers, level, describe).run(event, on_result, failed, recoverable)


class _Worker:
    """One spawned worker process and the parent's end of its pipe."""

    def __init__(self, ctx: Any, fn: Callable[[Any, Emit], Any], level: int) -> None:
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, fn, level), name="deepfuse-worker", daemon=True)
        try:
            self.process.start()
        finally:
            child.close()  # the worker's copy is its own: its end closes when it exits
        self.task: int | None = None  # the task index it runs
        self.ran: list[int] = []  # every task index it took
        self.ready = False  # it said it started
        self.dead = False

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:  # pragma: no cover
            pass


class _Pool:
    """The parent's side of a run: hands one task at a time to each idle worker, delivers what
    the workers send, notices workers that end, and stops them all on the way out."""

    def __init__(self, fn: Callable[[Any, Emit], Any], tasks: list[Any], workers: int, level: int,
                 describe: Callable[[Any], str] | None) -> None:  # fmt: skip
        self.fn, self.tasks, self.n, self.level, self.describe = fn, tasks, workers, level, describe
        self.workers: list[_Worker] = []

    def run(self, event: Callable[[int, str, Any], None], on_result: Callable[[Any, Any], None] | None,
            failed: Callable[[Any, BaseException], None], recoverable: tuple[type[BaseException], ...]) -> None:  # fmt: skip
        import multiprocessing as mp
        from multiprocessing.connection import wait

        ctx = mp.get_context("spawn")
        todo = deque(range(len(self.tasks)))
        left = len(self.tasks)
        try:
            for _ in range(self.n):
                self.workers.append(_Worker(ctx, self.fn, self.level))
            while left:
                for w in self.workers:
                    if w.task is None and todo and not w.dead:
                        w.task = todo.popleft()
                        w.ran.append(w.task)
                        w.conn.send((w.task, self.tasks[w.task]))
                live = [w for w in self.workers if not w.dead]
                # a timeout, so that Ctrl-C is seen even when another thread took the signal
                ready = wait([w.conn for w in live] + [w.process.sentinel for w in live], timeout=0.5)
                for w in live:
                    if w.conn in ready or w.process.sentinel in ready:
                        left -= self._serve(w, event, on_result, failed, recoverable)
                dead = [w for w in self.workers if w.dead]
                if dead:
                    raise self._died(dead, left)
            self._shutdown()
        except BaseException:
            self._stop()
            raise

    def _serve(self, w: _Worker, event: Callable[[int, str, Any], None], on_result: Callable[[Any, Any], None] | None,
               failed: Callable[[Any, BaseException], None], recoverable: tuple[type[BaseException], ...]) -> int:  # fmt: skip
        """Handle what ``w`` has sent (up to :data:`_BATCH` messages: a chatty worker does not
        keep the others waiting); mark it dead when its pipe ends. Returns the number of tasks
        finished."""
        done = 0
        for _ in range(_BATCH):
            try:
                if not w.conn.poll():
                    if w.process.exitcode is None:
                        return done
                    raise EOFError  # ended without closing the pipe first (killed)
                msg = w.conn.recv()
            except (EOFError, OSError):
                w.process.join(timeout=5.0)
                w.dead = True
                return done
            kind, i = msg[0], msg[1]
            if kind == "ready":
                w.ready = True
                continue
            if kind == "event":
                event(i, msg[2], msg[3])
                continue
            w.task = None
            done += 1
            if kind == "result":
                if on_result is not None:
                    on_result(self.tasks[i], msg[2])
            elif isinstance(msg[2], recoverable):
                failed(self.tasks[i], msg[2])
            else:
                raise msg[2]
        return done

    def _name(self, i: int) -> str:
        if self.describe is not None:
            try:
                return str(self.describe(self.tasks[i]))
            except Exception:  # pragma: no cover - a describe that fails names the task by number
                pass
        return f"task {i + 1} of {len(self.tasks)}"

    def _died(self, dead: list[_Worker], left: int) -> WorkerDiedError:
        """The error that stops the run: how each dead worker ended and what it was running."""
        parts = []
        for w in dead:
            code = w.process.exitcode
            if code is None:  # pragma: no cover - its pipe closed, the process lingers
                how = "closed its pipe"
            elif code < 0:
                try:
                    sig = signal.Signals(-code).name
                except ValueError:
                    sig = str(-code)
                how = f"was killed by signal {sig}" + (" (out of memory?)" if -code == signal.SIGKILL else "")
            else:
                how = f"exited with status {code}"
                if code > 128 and code - 128 in {s.value for s in signal.Signals}:
                    how += f" ({signal.Signals(code - 128).name})"  # a signal turned into SystemExit
            if not w.ready:
                what = "while starting (see the messages above)"
            elif w.task is not None:
                what = f"while running {self._name(w.task)}"
            else:
                what = "between tasks"
            parts.append(f"worker process {w.process.pid} {how} {what}")
        return WorkerDiedError(f"{'; '.join(parts)}: the run was stopped with {left} task(s) unfinished")

    def _shutdown(self) -> None:
        """After the last task: every worker told to exit and waited for (stopped if it hangs)."""
        for w in self.workers:
            try:
                w.conn.send(None)
            except OSError:  # pragma: no cover - it is gone already
                pass
        self._stop()

    def _stop(self) -> None:
        """Stop every worker: its pipe closed (an idle one exits on its own), SIGTERM for one
        running a task (it unwinds), SIGKILL for one still there :data:`TERM_GRACE_S` seconds
        later; all of them reaped."""
        workers, self.workers = self.workers, []
        for w in workers:
            w.close()
            if w.task is not None and w.process.exitcode is None:
                w.process.terminate()
        deadline = time.monotonic() + TERM_GRACE_S
        for w in workers:
            w.process.join(max(0.0, deadline - time.monotonic()))
        for w in workers:
            if w.process.exitcode is None:
                log.warning("worker process %s did not stop within %g s: killed", w.process.pid, TERM_GRACE_S)
                w.process.kill()
                w.process.join()
        for w in workers:  # its pipes now, not when a traceback that holds it is collected
            try:
                w.process.close()
            except ValueError:  # pragma: no cover - not reaped
                pass
