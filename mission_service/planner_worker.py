"""Planning off the control loop: a child process that owns a :class:`RouteCache`.

scipy's Dijkstra holds the GIL (a 1024 x 1024 search stalled a 5 ms loop on another thread for
268 ms when measured), so the search and the reference build run in a child process (forked from a
single-threaded fork server, never from the service's threads). The child
builds the graph once; each request carries the no-fly set, the start and the reference state to
continue from (:class:`~mission_service.core.planning.PlanRequest`).

Requests are bounded: at most one is in the child at a time and only the newest waits behind it
(a burst of threats triggers one replan; the pipe never fills, so ``submit`` never blocks).
A child that dies is seen by :meth:`PlannerWorker.poll` (:class:`WorkerDiedError`) and replaced by
:meth:`PlannerWorker.restart`; the flight director holds the vehicle meanwhile and times out a
child that hangs (then the service restarts it too).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from dataclasses import replace
from multiprocessing.connection import Connection
from typing import Any

from mission_service.core.planning import PlanRequest, PlanResult, RouteCache, solve_request
from mission_service.core.route import RouteSettings
from mission_service.core.terrain import Terrain

FORKSERVER_PRELOAD = ["mission_service.planner_worker", "mission_service.core.grid_search"]
"""Imported once by the fork server (itself started on the first worker): each worker, and each
restart of one, is then a fork of it instead of a new interpreter importing scipy and numba."""


class WorkerDiedError(RuntimeError):
    """The planner process is gone (crashed, killed)."""


def _worker_main(
    conn: Connection,
    heights: Any,
    dx: float,
    dy: float,
    s: RouteSettings,
    warmup: PlanRequest | None,
) -> None:
    routes = RouteCache(Terrain(heights_m=heights, dx_m=dx, dy_m=dy), s)
    if warmup is not None:
        solve_request(routes, warmup, time.perf_counter)  # pays for lazy imports, cold caches
    conn.send("ready")
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            return
        if req is None:
            return
        cpu0 = time.process_time()
        res = solve_request(routes, req, time.perf_counter)
        conn.send(replace(res, cpu_ms=(time.process_time() - cpu0) * 1e3))


class PlannerWorker:
    """Parent side: ``submit`` requests, ``poll`` answers, ``restart`` a dead or hung child,
    ``close`` it.

    ``warmup`` is solved once in the child before it reports ready (its answer is dropped), so
    that the first real replan does not pay for the child's cold start.
    """

    def __init__(
        self,
        terrain: Terrain,
        settings: RouteSettings,
        *,
        warmup: PlanRequest | None = None,
        start_timeout_s: float = 60.0,
    ) -> None:
        self._args = (terrain.heights_m, terrain.dx_m, terrain.dy_m, settings, warmup)
        self._start_timeout_s = start_timeout_s
        self.restarts = 0
        self._in_flight: PlanRequest | None = None
        self._next: PlanRequest | None = None
        self._start()

    def _start(self) -> None:
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(FORKSERVER_PRELOAD)
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(
            target=_worker_main, args=(child, *self._args), name="mission-planner", daemon=True
        )
        self._proc.start()
        child.close()
        try:
            ready = self._conn.poll(self._start_timeout_s) and self._conn.recv() == "ready"
        except (EOFError, OSError):
            ready = False
        if not ready:
            self._stop_child()
            raise RuntimeError(f"planner worker did not start (exit code {self._proc.exitcode})")

    @property
    def alive(self) -> bool:
        """True while the child runs."""
        return self._proc.is_alive()

    @property
    def busy(self) -> bool:
        """True while a request is being planned."""
        return self._in_flight is not None

    def submit(self, request: PlanRequest) -> None:
        """Plan ``request`` now, or after the one in flight (replacing any older waiting one)."""
        if self._in_flight is None:
            self._send(request)
        else:
            self._next = request

    def _send(self, request: PlanRequest) -> None:
        try:
            self._conn.send(request)
        except (OSError, ValueError) as err:
            raise WorkerDiedError(f"planner worker pipe: {err}") from None
        self._in_flight = request

    def poll(self) -> list[PlanResult]:
        """Every answer that has arrived; :class:`WorkerDiedError` when the child is gone."""
        out: list[PlanResult] = []
        try:
            while self._conn.poll():
                out.append(self._conn.recv())
                self._in_flight = None
                if self._next is not None:
                    waiting, self._next = self._next, None
                    self._send(waiting)
        except (EOFError, OSError) as err:
            raise WorkerDiedError(f"planner worker: {type(err).__name__}") from None
        if not out and not self._proc.is_alive():
            raise WorkerDiedError(f"planner worker exited (code {self._proc.exitcode})")
        return out

    def restart(self) -> None:
        """Replace the child (dead or hung): whatever it was planning is dropped."""
        self._stop_child()
        self._in_flight = self._next = None
        self.restarts += 1
        self._start()

    def _stop_child(self) -> None:
        if self._proc.is_alive():
            with contextlib.suppress(OSError, ValueError):
                self._conn.send(None)
            self._proc.join(timeout=1.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout=3.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=3.0)
        self._conn.close()

    def close(self) -> None:
        """Stop the child process (idempotent)."""
        if not self._conn.closed:
            self._stop_child()
