"""deepfuse._pool: what :func:`run_tasks` delivers when a task fails with a
recoverable error, in this process and in spawned workers."""

from __future__ import annotations

from deepfuse._pool import run_tasks


def _job(task, emit):
    emit("seen", task)
    if task == "bad":
        raise ValueError(f"task {task} failed")
    return task * 2


def test_a_recoverable_failure_in_process_goes_to_on_error_only():
    """One worker (run in this process): the failing task goes to ``on_error`` and to nothing
    else (no ``on_result`` for it, with a stale or missing result); the tasks before and after it
    still run and deliver their results, in order, after their events."""
    log = []
    run_tasks(
        _job,
        ["a", "bad", "c"],
        workers=1,
        on_event=lambda t, k, p: log.append(("event", t, k, p)),
        on_result=lambda t, r: log.append(("result", t, r)),
        on_error=lambda t, e: log.append(("error", t, str(e))),
        recoverable=(ValueError,),
    )
    assert log == [
        ("event", "a", "seen", "a"),
        ("result", "a", "aa"),
        ("event", "bad", "seen", "bad"),
        ("error", "bad", "task bad failed"),
        ("event", "c", "seen", "c"),
        ("result", "c", "cc"),
    ]
