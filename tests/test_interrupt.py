"""SIGINT (Ctrl-C) and SIGTERM during a run or a campaign: what it had is kept (a readable
table, a summary saying "interrupted"), one line on stderr, exit 128 + signal."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import time

import pyarrow.parquet as pq
import pytest
from child_process import ROOT, child_env, default_signals

from robq_sim.campaign import read_results


def _cli(*args: str, stderr_tty: bool) -> tuple[subprocess.Popen[bytes], int | None]:
    """Start the CLI; with ``stderr_tty`` its stderr is a pseudo-terminal (so the progress
    bar shows how far the run is), returned as the master fd; else in its own session
    (process group), as a terminal's foreground job."""
    cmd = [sys.executable, "-c", "import sys; from robq_sim.cli import main; sys.exit(main())", *args]
    if not stderr_tty:
        return subprocess.Popen(cmd, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                cwd=ROOT, start_new_session=True, preexec_fn=default_signals), None
    master, slave = pty.openpty()
    # a window size: tqdm draws nothing on a terminal 0 columns wide
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))
    proc = subprocess.Popen(cmd, env=child_env(), stdout=subprocess.PIPE, stderr=slave, cwd=ROOT,
                            preexec_fn=default_signals)
    os.close(slave)
    return proc, master


#: Long enough that a signal sent after the first rows lands mid-run on a fast machine (the
#: 1000-step arm run takes under half a second, a 400-run campaign under two): 200 s
#: simulated, and a campaign of several seconds.
_ARM_STEPS = 20000
_CAMPAIGN_RUNS = 5000

def _read_ready(master: int, wait: float) -> bytes | None:
    """What the pty has within ``wait`` s: None when nothing came, b"" when it closed."""
    r, _, _ = select.select([master], [], [], wait)
    if not r:
        return None
    try:
        return os.read(master, 4096)
    except OSError:  # EIO: the child closed the terminal
        return b""


def _read_until(master: int, pattern: str, timeout: float) -> str:
    """Read the pty until ``pattern`` matches (the progress bar's step count)."""
    buf = b""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        chunk = _read_ready(master, 0.5)
        if chunk is None:
            continue
        if not chunk:
            break
        buf += chunk
        if re.search(pattern, buf.decode(errors="replace")):
            return buf.decode(errors="replace")
    raise AssertionError(f"no {pattern!r} within {timeout} s; read {buf[-500:]!r}")


def _drain(master: int) -> str:
    out = b""
    while chunk := _read_ready(master, 0.2):
        out += chunk
    return out.decode(errors="replace")


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_during_arm_run_keeps_rows_and_says_interrupted(tmp_path, sig, code):
    out = tmp_path / "run"
    # long enough that the signal lands mid-run: the 10 s run takes under half a second now
    proc, master = _cli("run", "arm", "--steps", str(_ARM_STEPS), "--out", str(out), stderr_tty=True)
    assert master is not None
    try:
        # the bar counts finished steps: once it shows >= 20 of them, rows exist in memory
        _read_until(master, rf"\b([2-9]\d|\d{{3,}})/{_ARM_STEPS}\b", timeout=240)
        proc.send_signal(sig)
        rc = proc.wait(timeout=120)
        err = _drain(master)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    assert rc == code
    # one line, no traceback (the bar's carriage returns aside)
    lines = [ln for ln in re.split(r"[\r\n]+", err) if ln.strip() and "step/s" not in ln
             and f"/{_ARM_STEPS}" not in ln]
    assert "Traceback" not in err
    assert len(lines) == 1, lines
    name = signal.Signals(sig).name
    assert re.fullmatch(rf"robq-sim: interrupted by {name} at step \d+; what it had is kept in "
                        rf"{re.escape(str(out))}\s*", lines[0]), lines[0]
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["interrupted_by"] == name
    t = pq.read_table(out / "trajectory.parquet")
    k_stop = s["interrupted_at_step"]
    assert 20 <= k_stop < _ARM_STEPS
    # whole steps only: k = 0..k_stop on each of X, Y, Z, in the runner's order
    assert t.column("k").to_pylist() == [k for k in range(k_stop + 1) for _ in range(3)]
    assert t.column("axis").to_pylist()[:3] == ["X", "Y", "Z"]
    assert s["J_o"] == s["J_o"]  # the metrics of the rows kept (not NaN)
    assert not list(out.glob("*.png"))  # no figures after an interruption
    assert not list(out.glob("*.tmp"))


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_during_campaign_leaves_a_clean_directory(tmp_path, sig, code):
    spec = tmp_path / "c.toml"
    spec.write_text('name = "c"\nscenarios = ["paper-example2"]\ncontrollers = ["robust"]\n'
                    f'noise = ["uniform"]\nseeds = {_CAMPAIGN_RUNS}\n')
    out = tmp_path / "camp"
    proc, _ = _cli("campaign", str(spec), "--out", str(out), "--workers", "1", stderr_tty=False)
    try:
        # wait for the first stored part (runs are streamed to disk as they finish)
        end = time.monotonic() + 240
        while time.monotonic() < end and not list((out / "results.parquet").glob("part-*.parquet")):
            time.sleep(0.2)
        assert list((out / "results.parquet").glob("part-*.parquet")), "no run stored"
        # as at a terminal (Ctrl-C) or from a job manager: the signal reaches the whole
        # process group, the Dask workers included
        os.killpg(proc.pid, sig)
        _, err_b = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = err_b.decode(errors="replace")
    assert proc.returncode == code, err
    name = signal.Signals(sig).name
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    m = re.fullmatch(rf"robq-sim: interrupted by {name}; (\d+) new runs? stored in "
                     rf"{re.escape(str(out))} \((\d+) of the spec's {_CAMPAIGN_RUNS}\), run the same command "
                     r"again to resume", lines[0])
    assert m, lines[0]
    n, total = int(m.group(1)), int(m.group(2))
    assert 1 <= n == total < _CAMPAIGN_RUNS  # a fresh directory: every stored run is new
    assert not [p for p in out.rglob(".*") if p.is_file()]  # no temporary part left
    assert read_results(out).num_rows == n
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["invocations"][-1]["interrupted"] == name
    assert meta["invocations"][-1]["executed"] == n
