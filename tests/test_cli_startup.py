"""The command line starts light: building the parser and ``--help`` import no heavy library.

The time itself is measured by ``robq-sim bench``, not here; this checks the cause (what is
imported) in a fresh interpreter, where ``sys.modules`` starts empty of them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("cvxpy", "scipy", "mujoco", "dask", "distributed", "pyarrow", "matplotlib", "rerun",
         "dm_control", "numpy")

_PROBE = """
import contextlib, io, json, sys
{code}
heavy = {heavy!r}
print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}} & set(heavy))))
"""


def _heavy_imported_by(code: str) -> list[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE.format(code=code, heavy=HEAVY)],
        capture_output=True, text=True, env=env, timeout=120, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return list(json.loads(proc.stdout.strip().splitlines()[-1]))


def test_build_parser_imports_no_heavy_library() -> None:
    code = "from robq_sim.cli import build_parser\nbuild_parser()"
    assert _heavy_imported_by(code) == []


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["campaign", "--help"]])
def test_help_imports_no_heavy_library(argv: list[str]) -> None:
    code = (
        "from robq_sim.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try:\n"
        f"        main({argv!r})\n"
        "    except SystemExit as exc:\n"
        "        assert exc.code == 0, exc.code\n"
    )
    assert _heavy_imported_by(code) == []


def test_the_probe_sees_a_heavy_import() -> None:
    """Tamper: the same probe reports scipy and numpy when a module that needs them loads."""
    found = _heavy_imported_by("import robq_sim.control.lqg")
    assert "scipy" in found and "numpy" in found


def test_package_root_names_load_on_first_use() -> None:
    import robq_sim

    assert robq_sim.Ellipsoid.__module__ == "robq_sim.sets.ellipsoid"
    assert robq_sim.SetMembershipFilter.__name__ == "SetMembershipFilter"
    assert set(robq_sim.__all__) <= set(dir(robq_sim))
    with pytest.raises(AttributeError, match="no_such_name"):
        robq_sim.no_such_name  # noqa: B018


def test_cli_names_agree_with_the_registries() -> None:
    from robq_sim.cli.choices import (
        BACKEND_NAMES,
        CONTROLLER_NAMES,
        NOISE_MODEL_NAMES,
        builtin_scenario_names,
    )
    from robq_sim.control import BACKENDS, CONTROLLERS
    from robq_sim.noise import NOISE_MODELS
    from robq_sim.scenarios import builtin_scenarios

    assert tuple(CONTROLLERS) == CONTROLLER_NAMES
    assert tuple(BACKENDS) == BACKEND_NAMES
    assert tuple(NOISE_MODELS) == NOISE_MODEL_NAMES
    assert builtin_scenario_names() == builtin_scenarios()


#: What a fast-backend run must not load: the CVXPY oracle (loaded only on a fallback),
#: scipy.signal (and the scipy.stats it pulls in), pandas.
RUN_HEAVY = ("cvxpy", "clarabel", "scs", "scipy.signal", "scipy.stats", "pandas")

_RUN_PROBE = """
import json, sys
from robq_sim.runner import run
run({scenario!r}, seed=1, steps=2, backend={backend!r}, figures=False, progress=False)
print(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))
"""


def _loaded_by_run(scenario: str, backend: str) -> list[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    code = _RUN_PROBE.format(scenario=scenario, backend=backend, heavy=RUN_HEAVY)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr
    return list(json.loads(proc.stdout.strip().splitlines()[-1]))


@pytest.mark.parametrize("scenario", ["paper-example2", "arm"])
def test_fast_run_loads_no_oracle_and_no_scipy_signal(scenario: str) -> None:
    # arm: its axes are discretised by exact zero-order hold, the path that used scipy.signal
    assert _loaded_by_run(scenario, "fast") == []


def test_run_probe_sees_the_oracle() -> None:
    """Tamper: the same probe reports cvxpy when the run's backend is the CVXPY oracle."""
    assert "cvxpy" in _loaded_by_run("paper-example2", "cvxpy")


_COMPILED_RUN_PROBE = """
import json, sys
from robq_sim.kernels import set_kernel_path
from robq_sim.runner import run
set_kernel_path("compiled")
run({scenario!r}, seed=1, steps={steps}, figures=False, progress=False)
print(json.dumps(sorted(m for m in {modules!r} if m in sys.modules)))
"""

#: What a compiled-path paper-example2 run never calls from Python: scipy.linalg (its
#: LAPACK serves the numpy path and the checks of other inputs), numba's implementation
#: registries (needed to compile, not to load cached machine code).
COMPILED_RUN_UNUSED = ("scipy.linalg", "numba.np.random.generator_methods",
                       "numba.np.polynomial.polynomial_functions")


def _loaded_by_compiled_run(scenario: str, steps: int) -> list[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    code = _COMPILED_RUN_PROBE.format(scenario=scenario, steps=steps, modules=COMPILED_RUN_UNUSED)
    out = []
    for _ in range(2):  # the first process may compile and cache the kernels; the second loads
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              env=env, timeout=600, check=False)
        assert proc.returncode == 0, proc.stderr
        out = list(json.loads(proc.stdout.strip().splitlines()[-1]))
    return out


def test_a_compiled_run_loads_neither_scipy_linalg_nor_numbas_registries() -> None:
    assert _loaded_by_compiled_run("paper-example2", 30) == []


def test_compiled_run_probe_sees_scipy_linalg_and_the_registries() -> None:
    """Tamper: the same probe reports scipy.linalg where a run calls LAPACK from Python (the
    arm's zero-order hold, scipy.linalg.expm) and the registries where numba compiles (its
    joint-space kernels use numba.njit itself)."""
    assert _loaded_by_compiled_run("arm", 2) == sorted(COMPILED_RUN_UNUSED)


_KERNELS_PROBE = """
import json, sys
from robq_sim.kernels import set_kernel_path
from robq_sim.runner import run
set_kernel_path("compiled")
run("paper-example2", seed=1, steps={steps}, figures=False, progress=False)
loaded = {{}}
for name in ("robq_sim.control._fast_kernels", "robq_sim.sets.filter_kernels"):
    mod = sys.modules[name]
    for attr in sorted(vars(mod)):
        disp = getattr(mod, attr)
        if type(disp).__name__ == "OnFirstCallDispatcher":
            loaded[attr] = len(disp.overloads)
print(json.dumps(loaded))
"""


def test_a_run_loads_the_machine_code_of_the_kernels_it_calls_only() -> None:
    """An n = 2 run calls the loop bank's two kernels (its control step and its n = 2
    filter step, which hold the per-loop kernels' code): no other kernel, and none of another
    size (declared with a signature), is loaded from numba's cache."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", _KERNELS_PROBE.format(steps=2)],
                          capture_output=True, text=True, env=env, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    assert {"control_bank", "step2_bank", "control_step", "step2", "predict_n",
            "fuse_scalar_n"} <= set(loaded)
    assert loaded["control_bank"] == 1 and loaded["step2_bank"] == 1
    assert {k: v for k, v in loaded.items() if k not in ("control_bank", "step2_bank")} == \
        dict.fromkeys(set(loaded) - {"control_bank", "step2_bank"}, 0)
