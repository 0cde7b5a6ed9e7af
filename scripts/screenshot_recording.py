"""Screenshots of recordings in the real Rerun viewer: docs/rerun-setpoint.png,
docs/rerun-path.png, docs/rerun-paper.png.

The web viewer that ships with rerun-sdk (``rerun --serve-web``, bound to 127.0.0.1 on free
ports) serves the .rrd; headless Chromium with software rendering (SwiftShader), driven over
the DevTools protocol on a pipe, opens it and takes the screenshot once the viewer shows
data and two shots 15 s apart agree (after 60 s at first). Nothing else is needed: no
display, no GPU (Debian: ``apt-get install chromium``).

Usage::

    MUJOCO_GL=disable python scripts/screenshot_recording.py --case setpoint   # docs/rerun-setpoint.png
    MUJOCO_GL=disable python scripts/screenshot_recording.py --case path       # docs/rerun-path.png
    MUJOCO_GL=disable python scripts/screenshot_recording.py --case paper      # docs/rerun-paper.png
    python scripts/screenshot_recording.py RUN.rrd --out shot.png [--size 1600,1000]
        [--wait-s 60] [--chromium chromium]

A case runs its scenario in a temporary folder (:data:`CASES`: scenario, seed, steps),
records it as ``robq-sim view`` does and takes the shot at the run's last step.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MPLBACKEND", "Agg")
# this checkout's package, whatever else is installed
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

__all__ = ["CASES", "main", "screenshot"]

#: The documented screenshots: case -> (scenario, seed, steps or None for the scenario's).
CASES = {
    "setpoint": ("arm-servo", 3, 1000),   # a fixed setpoint, 10 s: the time axes of a long run
    "path": ("arm-servo-line", 3, 300),   # a line at its feed rate: the markers follow the tool
    "paper": ("paper-example2", 0, None),  # the paper's Example 2, 30 steps
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_http(url: str, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(0.3)
    raise RuntimeError(f"web viewer at {url}: expected it to answer within {timeout_s:g} s")


def _stop_group(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM to the process group ``proc`` leads (the wrapper and the viewer it started),
    SIGKILL if it is still there after 10 s."""
    import signal

    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=10)
            return
        except subprocess.TimeoutExpired:
            continue


def _same(a: Path, b: Path, tolerance: float = 0.02) -> bool:
    """Whether two screenshots differ in at most ``tolerance`` of their pixels (the
    latency counter and a blinking cursor change a few)."""
    import numpy as np
    from PIL import Image

    with Image.open(a) as ia, Image.open(b) as ib:
        x, y = np.asarray(ia.convert("RGB")), np.asarray(ib.convert("RGB"))
    return x.shape == y.shape and float(np.mean(np.any(x != y, axis=-1))) <= tolerance


def _rendered(png: Path) -> bool:
    """True when the screenshot shows the viewer, not its loading screen (a handful of
    colours): the viewer's plots, meshes and text give thousands."""
    from PIL import Image

    with Image.open(png) as img:
        return img.convert("RGB").getcolors(maxcolors=2000) is None


class _Browser:
    """Headless Chromium driven over the DevTools protocol on a pipe (fds 3 and 4,
    ``--remote-debugging-pipe``): real seconds of waiting, not virtual time (with
    ``--virtual-time-budget`` Chromium may shoot the viewer's loading screen at once)."""

    def __init__(self, chromium: str, size: tuple[int, int], profile: str) -> None:
        cmd_r, self._cmd_w = os.pipe()
        self._rep_r, rep_w = os.pipe()

        def child_fds() -> None:
            os.dup2(cmd_r, 3)
            os.dup2(rep_w, 4)

        self.proc = subprocess.Popen(
            [chromium, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run",
             f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
             "--remote-debugging-pipe", "about:blank"],
            pass_fds=(3, 4), preexec_fn=child_fds, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True)
        os.close(cmd_r)
        os.close(rep_w)
        self._buf = b""
        self._id = 0
        self.size = size

    def call(self, method: str, params: dict[str, Any] | None = None,
             session: str | None = None) -> dict[str, Any]:
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        while True:
            while b"\0" not in self._buf:
                chunk = os.read(self._rep_r, 1 << 16)
                if not chunk:
                    raise RuntimeError(f"chromium: the DevTools pipe closed during {method}")
                self._buf += chunk
            raw, self._buf = self._buf.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"chromium: {method}: {reply['error']}")
                return dict(reply.get("result", {}))

    def open(self, url: str) -> str:
        target = self.call("Target.createTarget", {"url": url})["targetId"]
        session = str(self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"])
        self.call("Emulation.setDeviceMetricsOverride", {"width": self.size[0], "height": self.size[1],
                                                         "deviceScaleFactor": 1, "mobile": False}, session)
        return session

    def capture(self, session: str, out: Path) -> None:
        data = self.call("Page.captureScreenshot", {"format": "png"}, session)["data"]
        out.write_bytes(base64.b64decode(data))

    def close(self) -> None:
        try:
            self.call("Browser.close")
        except (RuntimeError, OSError):
            pass
        _stop_group(self.proc)
        for fd in (self._cmd_w, self._rep_r):
            try:
                os.close(fd)
            except OSError:
                pass


def screenshot(rrd: Path, out: Path, *, size: tuple[int, int] = (1600, 1000),
               wait_s: float = 60.0, every_s: float = 15.0, max_wait_s: float = 600.0,
               chromium: str = "chromium") -> Path:
    """Serve ``rrd`` with the web viewer and write the viewer's screenshot to ``out``:
    after ``wait_s`` real seconds, then every ``every_s`` until the viewer shows data and two
    shots in a row agree (:func:`_same`; a busy machine can leave the plots half filled), at
    most ``max_wait_s``."""
    rerun_bin = shutil.which("rerun")
    chromium_bin = shutil.which(chromium)
    if rerun_bin is None or chromium_bin is None:
        raise SystemExit(f"expected `rerun` and `{chromium}` on PATH, found "
                         f"rerun={rerun_bin}, {chromium}={chromium_bin}")
    web_port, grpc_port = _free_port(), _free_port()
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    server = subprocess.Popen(
        [rerun_bin, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
         "--port", str(grpc_port), str(rrd)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
        start_new_session=True)  # its own group: the `rerun` wrapper starts the viewer binary
    profile = tempfile.mkdtemp(prefix="robq-chromium-")
    browser: _Browser | None = None
    try:
        _wait_http(f"http://127.0.0.1:{web_port}/", 60.0)
        proxy = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        url = f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(proxy, safe='')}"
        out.parent.mkdir(parents=True, exist_ok=True)
        browser = _Browser(chromium_bin, size, profile)
        session = browser.open(url)
        time.sleep(wait_s)
        shots = [out.with_name(f".{out.stem}.a{out.suffix}"), out.with_name(f".{out.stem}.b{out.suffix}")]
        browser.capture(session, shots[0])
        waited = wait_s
        while True:
            time.sleep(every_s)
            waited += every_s
            browser.capture(session, shots[1])
            if _rendered(shots[1]) and _same(shots[0], shots[1]):
                shots[1].replace(out)
                shots[0].unlink()
                break
            shots[1].replace(shots[0])
            if waited >= max_wait_s:
                shots[0].replace(out)
                raise SystemExit(f"chromium: the viewer was still changing after {waited:g} s; "
                                 f"the last shot is {out}")
    finally:
        if browser is not None:
            browser.close()
        _stop_group(server)
        shutil.rmtree(profile, ignore_errors=True)
    return out


def _case_recording(case: str, tmp: Path) -> Path:
    from robq_sim.runner import run
    from robq_sim.viewer import view_run

    scenario, seed, steps = CASES[case]
    run(scenario, seed=seed, steps=steps, out=tmp / case, figures=False, progress=False)
    return view_run(tmp / case)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rrd", nargs="?", type=Path, default=None,
                    help="recording to show (default: the --case run)")
    ap.add_argument("--case", choices=sorted(CASES), default="setpoint",
                    help="the run to record when no RRD is given (default setpoint)")
    ap.add_argument("--out", type=Path, default=None,
                    help="the PNG (default docs/rerun-CASE.png)")
    ap.add_argument("--size", default="1600,1000", help="window W,H in px")
    ap.add_argument("--wait-s", type=float, default=60.0,
                    help="real seconds before the first shot (then every 15 s until two agree)")
    ap.add_argument("--chromium", default="chromium")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.split(","))
    if args.out is None:
        args.out = Path(f"docs/rerun-{args.case}.png") if args.rrd is None else Path("shot.png")
    with tempfile.TemporaryDirectory() as tmp:
        rrd = args.rrd if args.rrd is not None else _case_recording(args.case, Path(tmp))
        out = screenshot(rrd, args.out, size=(w, h), wait_s=args.wait_s, chromium=args.chromium)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
