"""The ``robq-sim`` command line: argument parsing only; the work is in the modules."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MPLBACKEND", "Agg")
# Arrow's buffers from the C library's malloc, not its own jemalloc arenas (~4 MiB of a
# one-step run's 200; the command's tables are written once, no allocator-bound work)
os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")

from robq_sim.errors import ConfigError, RobqError

__all__ = ["build_parser", "main"]

_EPILOG = """\
Units: the arm and paper-example2 use mm and mm/s for states, mm for commands,
seconds for time. Outputs of `run`: DIR/trajectory.parquet (one row per axis and
step), DIR/summary.json (total cost J_o, containment rate, timings, versions) and
PNG figures. Progress bars go to stderr when it is a terminal (--quiet: none); the last
line on stdout says what the command wrote. Examples:
  robq-sim run paper-example2 --seed 7 --out runs/ex2
  robq-sim verify runs/ex2
  robq-sim bench --quick
"""


_QUIET_HELP = "no progress bars (shown on stderr when it is a terminal); results still print"


def build_parser() -> argparse.ArgumentParser:
    # Names only, from a standard-library module: --help must not import numpy, scipy, solvers.
    from robq_sim.cli.choices import (
        BACKEND_NAMES,
        CONTROLLER_NAMES,
        NOISE_MODEL_NAMES,
        builtin_scenario_names,
    )
    from robq_sim.solvers import SOLVERS

    ap = argparse.ArgumentParser(
        prog="robq-sim",
        description="Robust quadratic output-feedback control under bounded noise "
        "(Huang et al. 2022): set-membership filter + Theorem-1 SDP controller.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--quiet", action="store_true", help=_QUIET_HELP)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="one seeded closed-loop run; writes table, summary, figures",
                       description="One seeded closed-loop run. Writes OUT/trajectory.parquet, "
                       "OUT/summary.json and PNG figures; states in mm and mm/s on the arm and "
                       "paper-example2, time in s.")
    r.add_argument("scenario", help=f"built-in name ({', '.join(builtin_scenario_names())}) or a TOML path")
    r.add_argument("--seed", type=int, default=0,
                   help="seed of every random source: w, v and x(0) (default 0)")
    r.add_argument("--controller", choices=sorted(CONTROLLER_NAMES), default="robust",
                   help="robust = the paper's Theorem 1 (default); ce = certainty equivalence "
                   "(the same law without its compensation term); ofrmpc, ofrmpc-qb = "
                   "output-feedback robust MPC without / with quadratic boundedness; lqg = "
                   "Kalman filter + LQR")
    r.add_argument("--backend", choices=list(BACKEND_NAMES), default="fast",
                   help="the robust controller's solver: fast (exact, certified, ~25 us; "
                   "default) or cvxpy (the SDP through CVXPY)")
    r.add_argument("--solver", choices=list(SOLVERS), default="clarabel",
                   help="CVXPY solver for --backend cvxpy, fast's fallback and ofrmpc "
                   "(default clarabel)")
    r.add_argument("--noise", choices=list(NOISE_MODEL_NAMES), default=None,
                   help="noise model for w, v and x(0) (default: the scenario's, usually uniform)")
    r.add_argument("--steps", type=int, default=None,
                   help="number of control steps N (default: the scenario's)")
    r.add_argument("--out", required=True, type=Path,
                   help="output directory (created; one that holds a run is refused without "
                   "--overwrite, a non-empty one that holds none is always refused)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace the run in --out: its files (table, summary, figures, "
                   "recording) are removed first, anything else there is kept")
    r.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    r.add_argument("--rerun", type=Path, default=None, metavar="PATH.rrd",
                   help="also write a Rerun recording to this file (after the run)")
    r.add_argument("--rerun-spawn", action="store_true",
                   help="stream the run live, step by step, to a spawned Rerun viewer "
                   "(needs a display)")
    r.add_argument("--rerun-connect", default=None, metavar="ADDR",
                   help="stream the run live to a running Rerun viewer at HOST:PORT "
                   "(or a rerun+http:// URL)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="set",
                   help="override one scenario value, KEY dotted, VALUE a TOML value, e.g. "
                   "--set cost.Q='[[1, 0], [0, 0.001]]' --set filter.criterion=trace "
                   "(repeatable; applied after --overlay)")
    r.add_argument("--overlay", action="append", default=[], metavar="FILE.toml",
                   help="a small TOML file merged over the scenario (tables key by key; "
                   "repeatable)")

    v = sub.add_parser("verify", help="independently recheck every row of a run or a campaign",
                       description="Recheck a saved run with independent code, under the run's "
                       "own settings (filter criterion, skip/inflate events, waypoint frames): "
                       "each filter update; for the robust law the SDP's lambda and the "
                       "worst-case bound at the APPLIED u against the optimum (1e-6 relative); "
                       "recorded bounds; stage costs and stage cost <= bound; `contained` "
                       "against an interval test. Given a campaign directory, rechecks "
                       "containment and stage cost <= bound from its store alone. Cost: about "
                       "300-450 rows/s on arm runs (two SDPs and one filter update per row, "
                       "batched; measured on 2 shared cores), see docs/verify.md. Prints each check's worst "
                       "disagreement and its row, then a one-line summary; exits 1 if any "
                       "check fails.")
    v.add_argument("run_dir", type=Path, help="a directory written by `robq-sim run` or "
                   "`robq-sim campaign`")
    v.add_argument("--max-lambda", type=int, default=None, metavar="N",
                   help="solve the SDPs on the first N control rows only (default: all)")
    v.add_argument("--sample", type=int, default=None, metavar="N",
                   help="recompute the filter and the SDPs on N update rows per loop, drawn "
                   "by numpy.random.default_rng(0), plus every row with a filter event or "
                   "contained = False and each loop's first and last (the report says so); "
                   "the other checks still see every row")
    v.add_argument("--json", type=Path, default=None, metavar="PATH",
                   help="also write the report as JSON")

    b = sub.add_parser("bench", help="measure per-step latencies, agreement, whole-run speed",
                       description="Per-step latency (median, p99) of the robust controller "
                       "through CVXPY rebuilt, CVXPY parametrised (Clarabel, SCS) and fast; the "
                       "n-sweep (n = 2..12, fast vs CVXPY side by side, 200 instances per size); "
                       "the filter step at p = 1, 2, 3 outputs; fast-vs-CVXPY agreement over 1000 "
                       "random instances; a 30-step paper-example2 run; 10 s arm runs (inverse "
                       "dynamics, joint servos) beside raw mujoco.mj_step on the same model, and the "
                       "arm's inner loop alone. Every figure is measured in this call (figures of "
                       "earlier code: docs/performance.md). About 5 minutes on an idle "
                       "2-core machine; --quick about a minute.")
    b.add_argument("--json", type=Path, default=None, metavar="PATH", help="also write the figures as JSON")
    b.add_argument("--quick", action="store_true",
                   help="fewer repetitions and instances (a smoke run, as in CI)")
    b.add_argument("--campaign-runs", type=int, default=0, metavar="N",
                   help="also time a Dask campaign of N paper-example2 runs (runs per second; "
                   "docs/performance.md records 2000, about a minute on 2 cores)")
    b.add_argument("--containment-runs", type=int, default=0, metavar="N",
                   help="also run the containment benchmark: N seeded in-bound runs of both paper "
                   "examples x uniform/boundary/adversarial noise (robust, fast) on Dask, every "
                   "row tested (x - xhat)' P^-1 (x - xhat) <= 1 independently; the README figure "
                   "uses 10000 (about a minute on 2 workers; docs/performance.md also records "
                   "100000)")
    b.add_argument("--workers", default="2", metavar="N[,N...]",
                   help="--campaign-runs: the worker counts to run it on, one after another "
                   "(e.g. 1,2: the scaling, side by side; default 2)")
    b.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="--campaign-runs: an external Dask scheduler (its workers; --workers "
                   "is then ignored) instead of a LocalCluster")
    b.add_argument("--only-extra", action="store_true",
                   help="skip the standard sections; run only --campaign-runs / --containment-runs")

    idn = sub.add_parser(
        "identify", help="identify an arm scenario's robot per axis; writes a scenario for it",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Identify the robot of an arm scenario (either [arm] inner_loop) around its "
        "setpoint, along its path if it has one.\n\n"
        "Excitation: random-phase multisines on the Cartesian position command u (mm), peak "
        "--amplitude-mm per axis, lines on the DFT grid over --band-hz LO HI (Hz); experiments: each "
        "axis alone (the others held at 0), all three at once (uncorrelated: interleaved lines), and "
        "a held-out all-axes experiment with other phases. Each experiment is --periods x --n-period "
        "control periods (T = the scenario's dt) from rest.\n\n"
        "Per axis: (a 1/s^2, b 1/s) of x'' = a (u - x) - b x' (x mm, x' mm/s) through the exact "
        "ZOH by one-step prediction error; fit quality (NRMSE, VAF %) of the free-run position on "
        "the held-out experiment; W (mm^2, mm^2/s, (mm/s)^2) = --margin x the minimum-volume "
        "centred ellipsoid of the axis' one-step residuals on every fit experiment, and its max "
        "d'W^-1 d on the held-out one. Also a coupled 6-state, 3-input least-squares model and the "
        "cross coupling in %.\n\n"
        "Writes DIR/identified.toml (the scenario with each axis' identified a, b and own W, "
        "which `robq-sim run` accepts as it is), DIR/identification.json (per axis X, Y, Z: a, b, "
        "fit quality, W, validation max, excitation amplitude and band), DIR/report.md, "
        "DIR/response.png and DIR/residuals.png. The same arguments give the same files.")
    idn.add_argument("scenario", help="an arm scenario: built-in name or a TOML path")
    idn.add_argument("--out", required=True, type=Path, help="output directory (created)")
    idn.add_argument("--seed", type=int, default=0, help="seed of the multisines' phases (default 0)")
    idn.add_argument("--amplitude-mm", type=float, default=None, metavar="MM",
                     help="peak command excitation per axis, mm (default 2)")
    idn.add_argument("--band-hz", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                     help="excited band in Hz, below the Nyquist frequency 1/(2 dt) (default 0.2 8)")
    idn.add_argument("--n-period", type=int, default=None, metavar="N",
                     help="multisine period in control steps (default 250)")
    idn.add_argument("--periods", type=int, default=None, metavar="P",
                     help="periods per experiment (default 3)")
    idn.add_argument("--margin", type=float, default=None,
                     help="factor >= 1 on W's shape over the residuals' ellipsoid (default 1.2)")
    idn.add_argument("--overwrite", action="store_true", help="replace the outputs in an existing DIR")
    idn.add_argument("--data", choices=("truth", "tracker"), default="truth",
                     help="identify from the true states or from the tracker's readings (with the "
                          "scenario's [arm] tracker_latency_steps; default truth)")

    s = sub.add_parser("scenarios", help="list the built-in scenarios, or print one as a template",
                       description="List the built-in scenarios; --show NAME prints NAME's TOML "
                       "file, a template for your own (keys: docs/config.md).")
    s.add_argument("--show", metavar="NAME", default=None,
                   help="print the built-in scenario NAME's file (e.g. > mine.toml)")
    s.set_defaults(_dummy=True)

    vd = sub.add_parser("validate-decoupling", help="test the decoupled-axis assumption on the arm",
                        description="Does one decoupled second-order model per Cartesian axis, "
                        "with a bounded W, hold on the arm? --inner-loop joint-servo (the "
                        "industrial robots): an atlas per robot (--robots) and servo architecture "
                        "(--servo) over workspace poses (grid, shoulder, elbow, wrist): per pose the "
                        "identify experiment (per-axis a [1/s^2], b [1/s], W with and without the "
                        "command steps, its margin from held-out data, the coupled 6-state model) and "
                        "the 3x3 coupling frequency response (0.1 Hz to Nyquist); at home an amplitude "
                        "sweep, a 5 kg payload, line and circle paths, and the controllers side by side "
                        "on 20 paired seeds (robust decoupled and coupled, hold, PD, CE, LQG) with "
                        "bootstrap CIs, transfer of W across pose and payload; a verdict per region "
                        "with its criteria and their sensitivity. Runs on Dask, resumes from OUT; "
                        "prints its time estimate first. --inner-loop "
                        "inverse-dynamics (default; the assumption holds by construction there): "
                        "step and chirp identification of (a, b), coupling, a step-size sweep "
                        "into torque saturation, closed-loop residuals d'W^-1 d and the tightest "
                        "W. Writes OUT/report.md, OUT/decoupling.json and figures.")
    vd.add_argument("--out", type=Path, default=Path("decoupling"),
                    help="output directory (default ./decoupling)")
    vd.add_argument("--seed", type=int, default=3, help="seed of the closed-loop runs (default 3)")
    vd.add_argument("--quick", action="store_true", help="shorter experiments (a smoke run; with "
                    "joint-servo: the UR5, every servo, two poses, one feed rate)")
    vd.add_argument("--inner-loop", choices=("inverse-dynamics", "joint-servo"), default="inverse-dynamics",
                    help="the arm's inner loop: inverse-dynamics (default; the assumption holds by "
                    "construction there) or joint-servo (the workspace, feed-rate and payload map, "
                    "with the coupled 6-state design beside the decoupled loops, on Dask; an "
                    "interrupted map resumes from OUT)")
    vd.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="joint-servo map: Dask scheduler address (default: a LocalCluster)")
    vd.add_argument("--workers", type=int, default=None, help="joint-servo map: LocalCluster workers")
    vd.add_argument("--robots", nargs="+", default=None, metavar="ROBOT",
                    help="joint-servo atlas: the robots (default every registered one; --quick: ur5)")
    vd.add_argument("--servo", nargs="+", default=None, metavar="SERVO",
                    help="joint-servo atlas: the servo architectures (default every registered one)")

    vw = sub.add_parser("view", help="build a Rerun recording from a saved run directory",
                        description="Build the Rerun recording of a saved run from its "
                        "trajectory.parquet and summary.json, without simulating again. "
                        "Open it with `rerun PATH.rrd`.")
    vw.add_argument("run_dir", type=Path, help="a directory written by `robq-sim run`")
    vw.add_argument("--rerun", type=Path, default=None, metavar="PATH.rrd",
                    help="write here (default RUN_DIR/recording.rrd)")

    c = sub.add_parser("campaign", help="a grid of seeded runs on Dask, appended to results.parquet",
                       description="Run scenarios x controllers x noise x seeds on Dask "
                       "distributed. Each finished run is stored at once under OUT/results.parquet/; "
                       "running the same spec again skips what is stored, and a failing run "
                       "records its error while the others go on. A spec needs `scenarios`, "
                       "`controllers`, `noise` (lists) and `seeds` (a count or a list).")
    c.add_argument("spec", help="campaign TOML path, or the built-in 'paper'")
    c.add_argument("--out", required=True, type=Path, help="campaign directory (created or resumed)")
    c.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler address (default: an in-process LocalCluster)")
    c.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes")
    c.add_argument("--dashboard", default=None, metavar="ADDR",
                   help="where the LocalCluster's Dask dashboard listens: HOST:PORT, or none "
                   "(default 127.0.0.1, a free port: not reachable from other machines)")

    rp = sub.add_parser("report", help="report.md and figures from a campaign directory",
                        description="Cost distributions, robust/OFRMPC ratios with bootstrap 95% "
                        "intervals, estimation error over time, containment, and the paper's "
                        "figures beside ours: DIR/report.md and DIR/figures/*.png.")
    rp.add_argument("campaign_dir", type=Path, help="a directory written by `robq-sim campaign`")
    for cmd in sub.choices.values():  # every command takes --quiet after its name too
        if not any("--quiet" in a.option_strings for a in cmd._actions):
            cmd.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS,
                             help=_QUIET_HELP)
    return ap


def _cmd_run(args: argparse.Namespace) -> int:
    from robq_sim.cli.outcome import run_line
    from robq_sim.runner import run
    from robq_sim.scenarios import load_scenario

    scenario = args.scenario
    if args.set or args.overlay:
        scenario = load_scenario(args.scenario, overrides=args.set, overlay=args.overlay,
                                 origin="cli")
    live: list = []  # a LiveRecorder when streaming
    if args.rerun_spawn or args.rerun_connect:  # rerun is imported only here
        from robq_sim.viewer.live import LiveRecorder

        live.append(LiveRecorder(spawn=args.rerun_spawn, connect=args.rerun_connect,
                                 raise_errors=False))
    result = run(scenario, seed=args.seed, controller=args.controller, backend=args.backend,
                 solver=args.solver, noise=args.noise, steps=args.steps, out=args.out,
                 figures=not args.no_figures, overwrite=args.overwrite, recorders=live)
    if args.rerun:
        from robq_sim.viewer import record_run

        record_run(result.table, result.summary, path=args.rerun)
    viewer = live[0].where if live and live[0].error is None else None
    s = result.summary
    print(f"{s['scenario']} seed={s['seed']} controller={s['controller']} backend={s['backend']} "
          f"noise={s['noise']} steps={s['steps']}")
    print(f"  J_o = {s['J_o']:.6g}   containment = {100 * s['containment_rate']:.1f}%   "
          f"median solve = {s['median_solve_ms'] * 1e3:.1f} us   "
          f"filter = {s['median_filter_ms'] * 1e3:.1f} us")
    print(run_line(s, result.num_rows, args.out, args.rerun, viewer))
    if live and live[0].error is not None:
        raise live[0].error
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from robq_sim.verify import format_report, is_campaign_dir, verify_campaign, verify_run

    if is_campaign_dir(args.run_dir):
        rep = verify_campaign(args.run_dir)
    else:
        rep = verify_run(args.run_dir, max_lambda=args.max_lambda, sample=args.sample)
    text = format_report(rep)
    if args.json:
        from robq_sim.output.table import write_summary

        write_summary(args.json, rep.as_dict())
        text += f"; wrote {args.json}"  # the verdict stays the last line
    print(text)
    return 0 if rep.ok else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from robq_sim.bench.timing import format_table, run_benchmarks
    from robq_sim.cli.outcome import bench_line

    _check_bench_args(args)
    res = {} if args.only_extra else run_benchmarks(quick=args.quick)
    if args.containment_runs:
        _bench_containment(args, res)
    if args.campaign_runs:
        _bench_campaign(args, res)
    if not args.only_extra:
        print(format_table(res))
    if args.json:
        from robq_sim.output.table import write_summary

        write_summary(args.json, res)
    if not args.only_extra:
        print(bench_line(res, args.json))
    elif args.json:
        print(f"wrote {args.json}")
    return 0


def _check_bench_args(args: argparse.Namespace) -> None:
    """ConfigError for a negative run count, or --only-extra with nothing extra to run."""
    for flag, value in (("--campaign-runs", args.campaign_runs),
                        ("--containment-runs", args.containment_runs)):
        if value < 0:
            raise ConfigError(f"{flag}: expected a whole number >= 0, found {value}")
    if args.only_extra and not (args.campaign_runs or args.containment_runs):
        raise ConfigError("--only-extra: expected --campaign-runs N or --containment-runs N with it, "
                          "found neither")


def _bench_containment(args: argparse.Namespace, res: dict) -> None:
    """Run the containment benchmark, print its line and add it to ``res``."""
    from robq_sim.bench.containment import containment_benchmark

    c = containment_benchmark(args.containment_runs, progress=None)
    res["containment"] = c._asdict()
    print(f"containment: {c.misses} misses (independent test; table column: {c.table_misses}) "
          f"in {c.rows} rows of {c.ok_runs} runs ({c.failed_runs} failed), largest "
          f"(x - xhat)' P^-1 (x - xhat) = {c.max_mahalanobis:.17g}, {c.wall_s:.0f} s on "
          f"{c.workers} workers")


def _worker_counts(args: argparse.Namespace) -> list[int]:
    """The --workers counts (ConfigError unless whole numbers >= 1); the first only with
    --scheduler."""
    try:
        counts = [int(w) for w in str(args.workers).split(",")]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        raise ConfigError(f"--workers: expected whole numbers >= 1 separated by commas, "
                          f"found {args.workers!r}")
    if args.scheduler is not None:
        counts = counts[:1]
    return counts


def _bench_campaign(args: argparse.Namespace, res: dict) -> None:
    """Time the campaign on each worker count and add it to ``res``; with --only-extra,
    print its lines (the standard report prints them otherwise)."""
    from robq_sim.campaign import campaign_throughput

    counts = _worker_counts(args)
    rows = [campaign_throughput(args.campaign_runs, progress=None, workers=w,
                                scheduler=args.scheduler) for w in counts]
    res["campaign"] = rows[-1]
    if len(rows) > 1:
        res["campaign_scaling"] = rows
    if args.only_extra:
        from robq_sim.bench.timing import campaign_scaling_text, campaign_text

        for row in rows:
            print(campaign_text(row))
        if len(rows) > 1:
            print(campaign_scaling_text(rows))


def _raise_on_sigterm(signum: int, frame: object) -> None:
    from robq_sim.errors import RunInterrupted

    raise RunInterrupted(signum)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _cmd_identify(args: argparse.Namespace) -> int:
    import shlex

    from robq_sim.identify.command import identify_scenario
    from robq_sim.identify.experiment import ExperimentSettings

    kw = {k: v for k, v in (("amplitude_mm", args.amplitude_mm), ("n_period", args.n_period),
                            ("periods", args.periods), ("margin", args.margin)) if v is not None}
    if args.band_hz is not None:
        kw["band_hz"] = tuple(args.band_hz)
    kw["data"] = args.data
    settings = ExperimentSettings(**kw)
    parts = ["robq-sim", "identify", str(args.scenario), "--out", str(args.out)]
    if args.seed:
        parts += ["--seed", str(args.seed)]
    for flag, value in (("--amplitude-mm", args.amplitude_mm), ("--n-period", args.n_period),
                        ("--periods", args.periods), ("--margin", args.margin)):
        if value is not None:
            parts += [flag, str(value)]
    if args.band_hz is not None:
        parts += ["--band-hz", *(str(v) for v in args.band_hz)]
    if args.data != "truth":
        parts += ["--data", args.data]
    command = " ".join(shlex.quote(p) for p in parts)  # what reproduces the outputs
    from robq_sim.progress import progress_bar

    with progress_bar(total=None, desc="identify", unit="experiment") as bar:

        def progress(name: str, total: int) -> None:
            bar.update()
            bar.set_postfix(done=name, of=total)

        out = identify_scenario(args.scenario, args.out, seed=args.seed, settings=settings,
                                overwrite=args.overwrite, command=command, progress=progress)
    res = out.result
    print(f"{args.scenario} ({res.inner_loop}) identified at {[round(v, 4) for v in res.pose_m]} m, "
          f"seed {res.seed}")
    for nm in ("X", "Y", "Z"):
        f, wb = res.fits[nm], res.bounds[nm]
        q = f.quality_validation
        print(f"  {nm}: a = {f.a:.2f} 1/s^2  b = {f.b:.2f} 1/s  held-out NRMSE = {q.nrmse:.4f} "
              f"(VAF {q.vaf_pct:.2f} %)  held-out max d'W^-1 d = {wb.validation_max:.3f}")
    from robq_sim.cli.outcome import identify_line
    from robq_sim.identify.command import FILES

    print(identify_line(Path(args.out), FILES))
    return 0


def _show_scenario(name: str, names: list[str]) -> int:
    """Print the built-in scenario ``name``'s TOML text (ConfigError for another name)."""
    from importlib import resources

    if name not in names:
        raise ConfigError(f"--show: expected a built-in scenario name {names}, found {name!r}")
    sys.stdout.write((resources.files("robq_sim.scenarios") / f"{name}.toml").read_text(encoding="utf-8"))
    return 0


def main(argv: list[str] | None = None) -> int:
    """The command line; returns the exit code: 0 done, 1 verify found a failure or an
    unexpected error (one line; ROBQ_DEBUG=1 shows its traceback), 2 bad input or a file
    that cannot be read or written, 130 / 143 interrupted by SIGINT / SIGTERM (what the
    run had is kept)."""
    args = build_parser().parse_args(argv)
    import signal
    import threading

    from robq_sim.progress import set_progress

    if threading.current_thread() is threading.main_thread():  # SIGTERM as Ctrl-C: clean up
        signal.signal(signal.SIGTERM, _raise_on_sigterm)
    debug = os.environ.get("ROBQ_DEBUG", "") not in ("", "0")
    set_progress(False if args.quiet else None, lines=True)  # lines: off a terminal
    try:
        return _dispatch(args)
    except KeyboardInterrupt as exc:
        code = int(getattr(exc, "exit_code", 130))
        what = str(exc) if str(exc) else "interrupted by SIGINT"
        kept = (f"; what it had is kept in {args.out}"
                if getattr(exc, "k", None) is not None and getattr(args, "out", None) else "")
        print(f"robq-sim: {what}{kept}", file=sys.stderr)
        return code
    except RobqError as exc:
        if debug:
            raise
        print(f"robq-sim: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:
        if debug:
            raise
        where = exc.filename if exc.filename is not None else "?"
        also = f" -> {exc.filename2}" if exc.filename2 is not None else ""
        reason = exc.strerror or _one_line(exc) or type(exc).__name__
        print(f"robq-sim: error: {where}{also}: {reason}", file=sys.stderr)
        return 2
    except Exception as exc:
        if debug:
            raise
        print(f"robq-sim: internal error: {type(exc).__name__}: {_one_line(exc)[:300]} "
              "(a bug: please report it; ROBQ_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1
    finally:
        set_progress(None)


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from robq_sim.scenarios import builtin_scenarios, load_scenario

    if args.show is not None:
        return _show_scenario(args.show, builtin_scenarios())
    for name in builtin_scenarios():
        print(f"{name:16s} {load_scenario(name).description}")
    return 0


def _cmd_validate_decoupling(args: argparse.Namespace) -> int:
    from robq_sim.cli.outcome import decoupling_line
    from robq_sim.decoupling import validate_decoupling

    vres = validate_decoupling(args.out, seed=args.seed, quick=args.quick,
                               inner_loop=args.inner_loop, scheduler=args.scheduler,
                               workers=args.workers, robots=args.robots, servos=args.servo)
    if args.inner_loop == "joint-servo":
        for r in vres.get("atlas", []):
            print(f"  {r['robot']}/{r['servo']} {r['region']:9s} {r['verdict']}: "
                  f"{'; '.join(r.get('reasons', [])) or '-'}")
    print(decoupling_line(vres, args.out))
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from robq_sim.viewer import view_run

    path = view_run(args.run_dir, args.rerun)
    print(f"wrote {path} ({path.stat().st_size} bytes) from {args.run_dir}")
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from robq_sim.campaign import run_campaign
    from robq_sim.cli.outcome import campaign_line

    table = run_campaign(args.spec, args.out, scheduler=args.scheduler, workers=args.workers,
                         dashboard=args.dashboard)
    print(campaign_line(table, args.out))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from robq_sim.campaign import write_report

    report = write_report(args.campaign_dir)
    print(f"wrote {report} and {report.parent / 'figures'}/")
    return 0


#: Each command's function, by the name the parser gives it.
_COMMANDS = {
    "run": _cmd_run,
    "verify": _cmd_verify,
    "identify": _cmd_identify,
    "bench": _cmd_bench,
    "scenarios": _cmd_scenarios,
    "validate-decoupling": _cmd_validate_decoupling,
    "view": _cmd_view,
    "campaign": _cmd_campaign,
    "report": _cmd_report,
}


def _dispatch(args: argparse.Namespace) -> int:
    """Run the chosen command."""
    cmd = _COMMANDS.get(args.command)
    return cmd(args) if cmd is not None else 2
