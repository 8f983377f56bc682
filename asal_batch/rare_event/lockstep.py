"""Run several rare-event estimates in lockstep, their limit-state calls merged into one batch.

A subset simulation asks its limit state for a few dozen episodes at a time (one
Markov step of its chains); a batched simulator is efficient at a thousand. When
many independent estimates are wanted (one per install of a truss), running them
one after another leaves the batch mostly padding. :func:`run_lockstep` runs each
estimate in its own thread with its own ``g``; each call of ``g`` waits until every
estimate still running has made its call, then one of them evaluates all the
calls together (``evaluate_many``) and hands each its rows. Every estimate sees
exactly the values it would have seen alone, so its result is the same function
of its seed; only the batching changes.

The estimators are unchanged (they call an ordinary ``g``); the threads only
wait on each other, so the evaluation itself runs one batch at a time.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["LockstepAborted", "run_lockstep"]

#: Seconds between the main thread's checks for Ctrl-C while estimates run. choice.
JOIN_POLL_S = 0.2


class LockstepAborted(RuntimeError):
    """Raised in an estimate's thread when another estimate failed or the run was interrupted."""


class _Rendezvous:
    """Collects one ``g`` call from every running estimate, then evaluates them together."""

    def __init__(self, evaluate_many: Callable[[dict[int, np.ndarray]], dict[int, Any]], n: int):
        self.evaluate_many = evaluate_many
        self.cv = threading.Condition()
        self.running = n
        self.pending: dict[int, np.ndarray] = {}
        self.results: dict[int, Any] = {}
        self.error: BaseException | None = None

    def call(self, cid: int, u: np.ndarray):
        with self.cv:
            self._check()
            self.pending[cid] = u
            self._evaluate_if_complete()
            while cid not in self.results:
                self._check()
                self.cv.wait()
            return self.results.pop(cid)

    def leave(self) -> None:
        """An estimate finished (or failed): the others no longer wait for it."""
        with self.cv:
            self.running -= 1
            self._evaluate_if_complete()

    def abort(self, error: BaseException) -> None:
        with self.cv:
            if self.error is None:
                self.error = error
            self.cv.notify_all()

    def _check(self) -> None:
        if self.error is not None:
            raise LockstepAborted("another estimate of the lockstep run failed or the run was interrupted") \
                from self.error

    def _evaluate_if_complete(self) -> None:
        # Called with the lock held; every other running estimate is waiting in call().
        if not self.pending or len(self.pending) < self.running or self.error is not None:
            return
        batch, self.pending = dict(sorted(self.pending.items())), {}
        try:
            out = self.evaluate_many(batch)
        except BaseException as exc:
            self.error = exc
            self.cv.notify_all()
            raise
        missing = set(batch) - set(out)
        if missing:
            self.error = ValueError(f"evaluate_many returned no result for estimates {sorted(missing)}")
            self.cv.notify_all()
            raise self.error
        self.results.update(out)
        self.cv.notify_all()


def run_lockstep(tasks: Sequence[Callable[[Callable[[np.ndarray], Any]], Any]],
                 evaluate_many: Callable[[dict[int, np.ndarray]], dict[int, Any]],
                 on_done: Callable[[int, Any], None] | None = None) -> list[Any]:
    """Run ``tasks[i](g_i)`` concurrently, every round of ``g_i`` calls evaluated as one batch.

    Args:
        tasks: One callable per estimate; it receives its limit state ``g_i``
            (``u -> whatever evaluate_many returns for it``) and returns its result.
        evaluate_many: ``{i: u_i}`` for every estimate still running ->
            ``{i: result_i}``; called once per round, by one thread at a time,
            in increasing ``i``.
        on_done: Called in the estimate's thread with ``(i, result)`` as soon as it
            finishes (to save it at once, so an interruption loses only the rest).

    Returns:
        The tasks' results, in order.

    Raises:
        The first exception a task or ``evaluate_many`` raised (the other tasks are
        stopped); KeyboardInterrupt when interrupted (finished tasks have had
        their ``on_done``).
    """
    hub = _Rendezvous(evaluate_many, len(tasks))
    results: list[Any] = [None] * len(tasks)

    def worker(i: int) -> None:
        try:
            results[i] = tasks[i](lambda u, i=i: hub.call(i, u))
            if on_done is not None:
                on_done(i, results[i])
        except BaseException as exc:  # handed to the main thread below (the first one wins)
            hub.abort(exc)
        finally:
            try:
                hub.leave()  # may evaluate the others' round: its error is the hub's too
            except BaseException as exc:
                hub.abort(exc)

    threads = [threading.Thread(target=worker, args=(i,), daemon=True, name=f"lockstep-{i}")
               for i in range(len(tasks))]
    for t in threads:
        t.start()
    try:
        for t in threads:
            while t.is_alive():
                t.join(JOIN_POLL_S)
    except KeyboardInterrupt as exc:
        hub.abort(exc)
        raise
    if hub.error is not None:
        raise hub.error
    return results
