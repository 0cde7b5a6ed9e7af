"""Footprint benchmarks: the memory a run's rows hold per step, and the fixed cost (wall,
CPU, peak RSS) of a process that runs one step.

Both measure in the call: :func:`row_memory` the growth of the memory traced by Python
(``tracemalloc``: objects, lists, numpy buffers) plus Arrow's pool over the second half of
a run, per step, beside the size of one row of the finished Arrow table;
:func:`process_cost` a ``robq-sim run`` in a child process, by that child's own resource
usage (``os.wait4``), so the load of other processes does not enter its CPU time or RSS.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from typing import Any

__all__ = ["process_cost", "row_memory"]


def row_memory(steps: int = 20000, scenario: str = "paper-example2") -> dict[str, Any]:
    """Bytes a run holds per step, measured over its second half.

    A recorder placed after the table's own samples the traced Python memory
    (``tracemalloc``) plus the bytes allocated in Arrow's pool at step ``steps // 2`` and
    at the last step; their difference over the steps between is the growth per step,
    whatever holds it (the table's rows, the summary's events, anything kept per step).

    Parameters
    ----------
    steps : int, optional
        The run's steps (the growth is taken over the last half; >= 2).
    scenario : str, optional
        The scenario run (in memory: no files).

    Returns
    -------
    dict
        steps, rows (the table's), bytes_per_step (growth), arrow_row_bytes (the finished
        table's bytes per step), ratio (bytes_per_step / arrow_row_bytes).
    """
    import pyarrow as pa

    from robq_sim.output.recorders import Recorder, StepRecord
    from robq_sim.runner import run

    half = max(steps // 2, 1)
    marks: dict[int, int] = {}

    class _Probe(Recorder):
        def on_step(self, record: StepRecord) -> None:
            if record.k in (half, steps):
                marks[record.k] = tracemalloc.get_traced_memory()[0] + pa.total_allocated_bytes()

    run(scenario, seed=0, steps=2, figures=False, progress=False)  # imports and caches first
    tracemalloc.start()
    try:
        res = run(scenario, seed=0, steps=steps, figures=False, progress=False,
                  recorders=[_Probe()])
    finally:
        tracemalloc.stop()
    per_step = (marks[steps] - marks[half]) / (steps - half)
    loops = max(res.table.num_rows // (steps + 1), 1)
    arrow_row = res.table.nbytes / (res.table.num_rows / loops)
    return {"scenario": scenario, "steps": steps, "rows": res.table.num_rows,
            "bytes_per_step": per_step, "arrow_row_bytes": arrow_row,
            "ratio": per_step / arrow_row}


def process_cost(steps: int = 1, scenario: str = "paper-example2",
                 repeat: int = 3) -> dict[str, Any]:
    """The cost of a whole process: ``robq-sim run SCENARIO --steps STEPS --no-figures``
    in a child (into a temporary directory), ``repeat`` times.

    Parameters
    ----------
    steps : int, optional
        The run's steps (1: the fixed cost of a process).
    scenario : str, optional
        The scenario.
    repeat : int, optional
        Processes started one after another (the kernels' machine code is cached by the
        first, if it was not).

    Returns
    -------
    dict
        median and min of wall_s, cpu_s (the child's user + system time) and
        peak_rss_mib (its maximum resident set since exec, VmHWM, which the child reads
        at its end; ``wait4``'s ru_maxrss where /proc is missing), over the processes.
    """
    from pathlib import Path

    import numpy as np

    import robq_sim

    walls, cpus, rss = [], [], []
    # The child writes its own peak RSS since exec (VmHWM) to a file at the end: the
    # parent's wait4 ru_maxrss would also count the pages of this (large) parent that the
    # child held between fork and exec, since Linux carries that high-water mark over exec.
    code = ("import sys\nhwm_path = sys.argv.pop(1)\nfrom robq_sim.cli import main\ntry:\n"
            "    rc = main()\nfinally:\n    try:\n"
            "        hwm = [ln for ln in open('/proc/self/status') if ln.startswith('VmHWM:')]\n"
            "        open(hwm_path, 'w').write(hwm[0].split()[1] if hwm else '')\n"
            "    except OSError:\n        pass\nsys.exit(rc)")
    # the child runs this process's robq_sim: its root first on the path, and a working
    # directory of its own (``-c`` puts the working directory first, which may hold another
    # checkout)
    root = str(Path(robq_sim.__file__).resolve().parents[1])
    env = {**os.environ,
           "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
    for _ in range(repeat):
        with tempfile.TemporaryDirectory(prefix="robq-proc-") as tmp:
            hwm_file = os.path.join(tmp, "vmhwm_kib")
            cmd = [sys.executable, "-c", code, hwm_file, "run", scenario, "--steps", str(steps),
                   "--no-figures", "--quiet", "--out", os.path.join(tmp, "r")]
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                    cwd=tmp, env=env)
            _, status, usage = os.wait4(proc.pid, 0)
            walls.append(time.perf_counter() - t0)
            proc.returncode = os.waitstatus_to_exitcode(status)
            err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
            if proc.stderr:
                proc.stderr.close()
            if proc.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd[4:])}: exit {proc.returncode}: {err.strip()}")
            cpus.append(usage.ru_utime + usage.ru_stime)
            own = Path(hwm_file).read_text().strip() if os.path.exists(hwm_file) else ""
            rss.append(float(own) / 1024.0 if own else usage.ru_maxrss / 1024.0)  # KiB
    return {"scenario": scenario, "steps": steps, "processes": repeat,
            "wall_s": float(np.median(walls)), "min_wall_s": float(np.min(walls)),
            "cpu_s": float(np.median(cpus)), "min_cpu_s": float(np.min(cpus)),
            "peak_rss_mib": float(np.median(rss)), "max_peak_rss_mib": float(np.max(rss))}


def main(argv: list[str] | None = None) -> int:
    """``python -m robq_sim.bench.footprint [STEPS]``: both measures, printed."""
    steps = int((argv if argv is not None else sys.argv[1:] or ["20000"])[0])
    rm = row_memory(steps)
    print(f"rows held per step over the second half of a {rm['steps']}-step {rm['scenario']} "
          f"run: {rm['bytes_per_step']:.0f} B ({rm['ratio']:.2f}x the Arrow row, "
          f"{rm['arrow_row_bytes']:.0f} B)")
    pc = process_cost()
    print(f"process of a {pc['steps']}-step run: {pc['wall_s']:.2f} s wall, {pc['cpu_s']:.2f} s "
          f"CPU, {pc['peak_rss_mib']:.0f} MiB peak RSS (median of {pc['processes']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
