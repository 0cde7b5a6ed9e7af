"""robq_sim.linalg.lapack is scipy.linalg.lapack, imported on the first use of a name."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

_PROBE = """
import json, sys
import robq_sim.linalg as la
before = "scipy.linalg" in sys.modules
L, info = la.lapack.dpotrf([[4.0, 2.0], [2.0, 3.0]], lower=1, clean=1)
print(json.dumps([before, "scipy.linalg" in sys.modules, L.tolist(), int(info)]))
"""


def test_importing_the_helpers_does_not_import_scipy_linalg_a_call_does() -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                          env=env, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    before, after, L, info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (before, after, info) == (False, True, 0)
    # Cholesky's backward error: |L L' - S| <= (n + 1) eps |L| |L'| entrywise, |L||L'| <= 4 here
    tol = 3 * np.finfo(float).eps * 4.0
    assert np.allclose(np.array(L) @ np.array(L).T, [[4.0, 2.0], [2.0, 3.0]], rtol=0, atol=tol)


def test_the_names_are_scipys_and_stay_bound() -> None:
    from scipy.linalg import lapack as scipy_lapack

    from robq_sim.linalg import lapack

    assert lapack.dpotrs is scipy_lapack.dpotrs
    assert "dpotrs" in vars(lapack)  # later reads are plain attribute reads
    with pytest.raises(AttributeError, match="no_such_routine"):
        lapack.no_such_routine  # noqa: B018
    with pytest.raises(AttributeError):
        lapack.__wrapped__  # noqa: B018  (dunders never import: copy, pickle, inspect)
