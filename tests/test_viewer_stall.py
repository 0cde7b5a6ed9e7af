"""A live stream to a Rerun viewer that is not there, or that takes the connection and reads
nothing: the run goes on with a one-line warning, and SIGINT / SIGTERM end it as they end any
run (one line, exit 130 / 143, the table kept). Every wait here has a timeout, and the child
is killed at the end whatever happened, so this test cannot hang."""

from __future__ import annotations

import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from child_process import ROOT, child_env, default_signals

#: Long enough that the SDK's channel fills well before the end (it fills ~10-40 s into a
#: paper-example2 run on this machine; the whole run takes minutes): the signal lands mid-run.
STEPS = "400000"
#: The warning comes at once for a closed port (a refused TCP connection) and within the
#: channel's filling + STALL_S for a silent listener; 240 s leaves room for a loaded machine.
WARN_TIMEOUT_S = 240.0
#: After the signal: the stalled sender is given up after STALL_S (5 s) and the summary is
#: written; 60 s for a loaded machine.
EXIT_TIMEOUT_S = 60.0


@contextmanager
def _viewer(kind: str) -> Iterator[int]:
    """A loopback port: ``closed`` (nothing listens) or ``silent`` (a listener whose
    connections the kernel completes and nobody reads)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    if kind == "closed":
        srv.close()
        yield port
        return
    srv.listen(16)
    try:
        yield port
    finally:
        srv.close()


def _read_line_with(proc: subprocess.Popen[str], word: str, timeout: float) -> tuple[str, str]:
    """stderr read until a line holding ``word`` (or the timeout): (that line, all read)."""
    assert proc.stderr is not None
    seen, deadline = "", time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        ready, _, _ = select.select([proc.stderr], [], [], 1.0)
        if ready:
            line = proc.stderr.readline()
            seen += line
            if word in line:
                return line, seen
    return "", seen


@pytest.mark.parametrize(("kind", "sig", "code"), [("closed", signal.SIGINT, 130),
                                                   ("silent", signal.SIGTERM, 143)])
def test_a_viewer_that_does_not_read_neither_blocks_the_run_nor_the_signal(
        tmp_path: Path, kind: str, sig: signal.Signals, code: int) -> None:
    out = tmp_path / "run"
    with _viewer(kind) as port:
        cmd = [sys.executable, "-c", "import sys; from robq_sim.cli import main; sys.exit(main())",
               "run", "paper-example2", "--steps", STEPS, "--out", str(out), "--no-figures",
               "--quiet", "--rerun-connect", f"127.0.0.1:{port}"]
        proc = subprocess.Popen(cmd, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, cwd=ROOT, start_new_session=True,
                                preexec_fn=default_signals)
        try:
            warning, seen = _read_line_with(proc, "warning", WARN_TIMEOUT_S)
            assert warning, f"no warning within {WARN_TIMEOUT_S} s; stderr: {seen[-2000:]}"
            assert f"Rerun viewer at 127.0.0.1:{port}" in warning and "dropped" in warning
            assert proc.poll() is None, "the run should go on after the warning"
            time.sleep(1.0)  # the run steps on, without the viewer
            proc.send_signal(sig)
            try:
                _, err = proc.communicate(timeout=EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{sig.name} did not end the run within {EXIT_TIMEOUT_S} s")
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    lines = [ln for ln in err.splitlines() if ln.startswith("robq-sim:")]
    assert proc.returncode == code, err[-2000:]
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"robq-sim: interrupted by {sig.name} at step ")
    assert lines[0].endswith(f"what it had is kept in {out}"), lines
    assert "Traceback" not in err
    table = pq.read_table(out / "trajectory.parquet")
    assert table.num_rows > 0
