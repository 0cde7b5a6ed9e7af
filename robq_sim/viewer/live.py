"""Live recordings: a :class:`~robq_sim.output.recorders.Recorder` that streams a run to Rerun
while it steps.

The runner hands every finished step to the recorder; the recorder turns it into the same
table rows the saved table holds (the runner's own row builder) and, at most every
``flush_s`` seconds of wall time, hands the rows gathered so far to the
:class:`~robq_sim.viewer.writer.RecordingWriter` that the post-hoc path uses too. So a
viewer sees the run step by step, and a live recording holds what a post-hoc one of the same
run holds. Only a run given a LiveRecorder imports rerun.

Sending never holds up the run, nor Ctrl-C: the batches go to Rerun from a sender thread
(the SDK blocks a sender once its channel is full, which a viewer that does not read makes
happen). A viewer address where nothing listens, or a viewer that leaves a batch unsent for
:data:`STALL_S` seconds, drops the live stream with a one-line warning on stderr; the run
goes on, and the recorder's ``error`` (raised from :meth:`LiveRecorder.close` unless
``raise_errors=False``) names the viewer."""

from __future__ import annotations

import atexit
import queue
import socket
import sys
import threading
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from robq_sim.errors import InputError, ViewerError
from robq_sim.output.recorders import Recorder, RunEnd, StepRecord, table_row
from robq_sim.output.table import TrajectoryRecorder
from robq_sim.viewer.writer import (
    DEFAULT_TRAIL_STEPS,
    RecordingWriter,
    check_options,
    flush,
    open_stream,
)

__all__ = ["DEFAULT_FLUSH_S", "SEND_SHARE", "STALL_S", "LiveRecorder"]

#: Wall time (s) between two batches sent to the viewer: 10 updates a second.
DEFAULT_FLUSH_S = 0.1
#: At most this share of the run's wall time goes to sending: after a batch that took d s,
#: the next waits at least d / share - d s (so a slow machine gets fewer, larger batches).
SEND_SHARE = 0.2
#: A batch still unsent after this wall time (s) means the viewer is not receiving: the
#: Rerun SDK's own gRPC client gives up connecting after 5 s, the same figure.
STALL_S = 5.0
#: Wall time (s) to wait for the TCP connection that tells whether anything listens.
CONNECT_TIMEOUT_S = 2.0

_OPEN: weakref.WeakSet[LiveRecorder] = weakref.WeakSet()


def _address(connect: str) -> tuple[str, int] | None:
    """(host, port) of a ``HOST:PORT`` or ``rerun+http://HOST:PORT/proxy`` address, or
    None when it names neither (the SDK then reports it)."""
    url = urlsplit(connect if "://" in connect else f"rerun+http://{connect}")
    try:
        port = url.port
    except ValueError:
        return None
    if not url.hostname:
        return None
    if port is None:
        port = 443 if url.scheme.endswith("https") else 9876
    return url.hostname, port


def _nothing_listens(connect: str) -> str | None:
    """Why nothing can be listening at ``connect`` (a refused or timed-out TCP connection),
    or None when a connection was accepted (or the address is not host:port)."""
    addr = _address(connect)
    if addr is None:
        return None
    try:
        with socket.create_connection(addr, timeout=CONNECT_TIMEOUT_S):
            return None
    except OSError as exc:
        return exc.strerror or type(exc).__name__


class LiveRecorder(Recorder):
    """Stream a run to ``path`` (.rrd), a spawned viewer (``spawn``) and/or a running one
    (``connect``, ``HOST:PORT`` or a ``rerun+http://`` URL) as it steps. The sinks open here,
    so a viewer that can't be started fails before the run. ``flush_s``: wall time (s)
    between batches, or longer so that sending takes at most :data:`SEND_SHARE` of the
    wall time (0: every step on its own). Pass it to ``run(..., recorders=[...])``.
    A viewer that can't be reached is a ViewerError from :meth:`close` (the run's other
    recorders are closed first); with ``raise_errors=False`` it is kept in ``error``
    instead, for a caller that reports it after writing its files."""

    def __init__(self, *, path: Path | None = None, spawn: bool = False,
                 connect: str | None = None, flush_s: float = DEFAULT_FLUSH_S,
                 feasible_set_scale: float | None = None,
                 trail_steps: int = DEFAULT_TRAIL_STEPS, ellipse_points: int = 64,
                 raise_errors: bool = True) -> None:
        check_options(trail_steps, ellipse_points, feasible_set_scale)
        if not isinstance(flush_s, (int, float)) or not flush_s >= 0:
            raise InputError(f"flush_s: expected a number of seconds >= 0, found {flush_s!r}")
        self.flush_s = float(flush_s)
        self.where = connect if connect is not None else ("the spawned viewer" if spawn else str(path))
        self.raise_errors = raise_errors
        self.error: ViewerError | None = None
        self.dropped = False
        why = _nothing_listens(connect) if connect is not None else None
        if why is not None:  # say so now, not after the run; the other sinks still get it
            self._warn(f"expected a viewer listening, found none ({why})")
            connect = None
        self.stream = (open_stream(path=path, spawn=spawn, connect=connect)
                       if (path is not None or spawn or connect is not None) else None)
        self.path = Path(path) if path is not None else None
        self._opts: dict[str, Any] = {"feasible_set_scale": feasible_set_scale,
                                      "trail_steps": trail_steps, "ellipse_points": ellipse_points}
        self.writer: RecordingWriter | None = None
        self.rows = TrajectoryRecorder()
        self.steps_seen: list[int] = []
        self._next_send = time.perf_counter() + self.flush_s
        self.closed = False
        # the sender thread: one job at a time; _busy_since is set while a job runs
        self._jobs: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._busy_since: float | None = None
        self._failure: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._disconnecting: threading.Thread | None = None
        if self.stream is not None:
            self._thread = threading.Thread(target=self._serve, name="robq-sim rerun sender",
                                            daemon=True)
            self._thread.start()
            _OPEN.add(self)

    # ---------------------------------------------------------------- the sender thread

    def _serve(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            self._busy_since = time.monotonic()
            try:
                job()
            except BaseException as exc:  # handed to the run's thread
                self._failure = exc
                return
            finally:
                self._busy_since = None

    def _idle(self) -> bool:
        return self._busy_since is None and self._jobs.empty()

    def _stalled(self) -> bool:
        since = self._busy_since
        return since is not None and time.monotonic() - since > STALL_S

    def _raise_failure(self) -> None:
        exc, self._failure = self._failure, None
        if exc is not None:
            self.dropped = True
            raise exc

    def _warn(self, why: str) -> None:
        """A one-line warning now, ``error`` for the end of the run."""
        self.error = ViewerError(f"Rerun viewer at {self.where}: {why}; the live stream was "
                                 f"dropped, the run went on")
        print(f"robq-sim: warning: Rerun viewer at {self.where}: {why}; the live stream is "
              f"dropped, the run goes on", file=sys.stderr, flush=True)

    def _drop(self, why: str) -> None:
        """Stop streaming (every sink of the stream): warn, and free a blocked sender."""
        if self.dropped:
            return
        self.dropped = True
        self._warn(why)
        if self.stream is not None:
            # disconnecting lets the SDK drop what it holds, which frees a blocked sender;
            # it can take the SDK's 5 s, so not on the run's thread
            self._disconnecting = threading.Thread(target=self.stream.disconnect, daemon=True,
                                                   name="robq-sim rerun disconnect")
            self._disconnecting.start()

    def _wait(self, until: Callable[[], bool]) -> bool:
        """Wait (in short slices, so a signal is handled) until ``until()`` or a stall."""
        while not until():
            if self._stalled():
                return False
            time.sleep(0.01)
        return True

    def start(self, summary: dict[str, Any]) -> None:
        if self.stream is not None:
            self.writer = RecordingWriter(self.stream, dict(summary), **self._opts)
        self._started = True

    def on_step(self, record: StepRecord) -> None:
        if not getattr(self, "_started", False):
            raise InputError("LiveRecorder: expected start(summary) before the first step, "
                             "found a step first (pass it to run(..., recorders=[...]))")
        self.steps_seen.append(record.k)
        if self.dropped:
            return
        self._raise_failure()
        for loop in record.loops:
            self.rows.append(table_row(loop, record.k, record.t, record.extras))
        if self._stalled():
            self._drop(f"not receiving (a batch unsent after {STALL_S:g} s)")
            return
        if self.flush_s == 0.0:  # every step on its own: wait for the previous one
            if not self._wait(self._idle):
                self._drop(f"not receiving (a batch unsent after {STALL_S:g} s)")
                return
        elif time.perf_counter() < self._next_send or not self._idle():
            return  # the rows wait for the next batch
        self._send()

    def _send(self) -> None:
        """Hand the rows gathered so far to the sender thread (which must be idle)."""
        if self.writer is None or self.rows.rows == 0:
            return
        table, self.rows = self.rows.table(), TrajectoryRecorder()
        writer = self.writer

        def job() -> None:
            t0 = time.perf_counter()
            writer.write(table)
            t1 = time.perf_counter()
            self._next_send = t1 + max(self.flush_s, (t1 - t0) * (1.0 / SEND_SHARE - 1.0))

        self._next_send = float("inf")  # set by the job when the batch is sent
        self._jobs.put(job)

    def close(self, end: RunEnd) -> None:
        """Send what is left (also after a failure or an interruption: what the run had),
        waiting at most :data:`STALL_S` for a batch the viewer does not take."""
        if self.closed:
            return
        self.closed = True
        try:
            self._finish()
        except ViewerError as exc:
            self.error = exc
        if self.error is not None and self.raise_errors:
            raise self.error

    def _finish(self) -> None:
        if self._thread is None or self.stream is None:
            return
        stream, writer, where = self.stream, self.writer, self.where
        try:
            if not self.dropped:
                self._raise_failure()
                stalled = not self._wait(self._idle)
                if not stalled:
                    self._send()
                    if writer is not None:
                        self._jobs.put(writer.close)
                    self._jobs.put(lambda: flush(stream, where))
                    stalled = not self._wait(self._idle)
                if stalled:
                    self._drop(f"not receiving (a batch unsent after {STALL_S:g} s)")
                else:
                    self._raise_failure()
        finally:
            self._jobs.put(None)
            if not self.dropped:
                stream.disconnect()
            thread, deadline = self._thread, time.monotonic() + STALL_S
            while thread.is_alive() and time.monotonic() < deadline:  # the disconnect frees it
                thread.join(0.05)
            if not self._blocked():
                _OPEN.discard(self)

    def _blocked(self) -> bool:
        """Whether a thread of this recorder is still in the SDK."""
        return any(t is not None and t.is_alive() for t in (self._thread, self._disconnecting))


@atexit.register
def _release_at_exit() -> None:
    """At exit, a sender thread still blocked in the SDK (a viewer that took the connection
    and reads nothing: neither the SDK's flush nor its disconnect returns then) is left
    blocked, and the SDK's own exit flush, which would wait for it forever, is not run."""
    stuck = False
    for live in list(_OPEN):
        live._jobs.put(None)
        deadline = time.monotonic() + 0.5
        while live._blocked() and time.monotonic() < deadline:
            time.sleep(0.01)
        stuck = stuck or live._blocked()
    if stuck:
        import rerun

        rerun.unregister_shutdown()
