"""Pinned sha256 of the trajectory tables of the shipped scenarios (timing columns dropped).

These hashes were recorded from the code before the environment/task/loop reshaping
(issue 13) and pin that the reshaping changed no number: the same seed must give the
same table bit for bit. A change of any value, column name or column order changes the
hash. A deliberate change of the numbers (a new solver path, a new column) must re-pin
them and say why in its commit.

Re-pinned once since: the filter's outward-safe rounding inflation and its uncapped
Newton q (issue 11) moved the tables by round-off only: largest change relative to each
column's scale 4.3e-12 on the paper examples (P), 6.8e-7 on the arm (torque_4, a wrist
torque near zero whose round-off the inverse-dynamics loop amplifies), 1.3e-9 on the
tool quaternion. And arm-waypoints once more for the fast solver's driver fixes
(issue 14): at k = 168 a step the old driver left to the CVXPY fallback is now certified
by the fast path; lambda agrees to 1e-10 there, u (flat optimum, ill-determined) moves by
2e-6 relative, and the later rows by up to 1.5e-7.

Re-pinned the arm rows for the compiled inner loop (issue 14): J^-1 by LU instead of the
SVD where s_min >= threshold is proven, another summation order. Round-off only; against
the previous loop (which reproduces the previous pins bit for bit), largest change
relative to each column's scale: 5e-14 on the states, 4e-13 on u (1.7e-10 on
arm-waypoints, after the flat optimum at k = 168), 1e-11 on the torques relative to the
largest torque (3.9e-7 of torque_4's own peak, under 1e-6 N m), 1.6e-9 on the tool
quaternion's near-zero components.

Re-pinned every table for the one-call compiled control step (issue 14): the n = 2 loops
now run the whitened compiled kernel instead of the Python float driver (a Cholesky factor
of Q instead of its symmetric square root, lambda_max in closed form). Round-off only;
against the previous code (commit d467283, which reproduces the previous pins bit for bit),
largest change relative to each group of columns' scale: 1.2e-15 on the paper examples
(u, lambda, the states, P); 1e-13 on u and 2e-14 on the states of the arm runs; on
arm-waypoints, after the flat optimum at k = 168, 2.3e-11 on u and 1.5e-12 on the states;
1.4e-12 on the torques relative to the largest torque (2.3e-7 of torque_4's own peak, a
wrist torque near zero), 1.3e-9 of the tool quaternion's near-zero components' own peaks.

Then, merged with it, re-pinned every row for the compiled n = 2 filter step (issue 14): A P A^T and the
centre in scalars instead of numpy's BLAS products (another summation order, no fused
multiply-adds), and the fusion's rounding cover now also bounds the rounding of
delta = y - C xhat (a slightly larger inflation, ~1e-12). Round-off only; against main
(d467283), largest change relative to each column's scale: 2.2e-12 on the paper
examples (P_1_1; 7e-13 on lambda, 3e-13 on u and xhat), 6.6e-13 on the arm's u
(1.9e-10 on arm-waypoints), 3.6e-7 on torque_4 (the near-zero wrist torque whose
round-off the inverse-dynamics loop amplifies, as before), 1.5e-9 on the tool
quaternion's near-zero components.
The hashes below are of the code with both. Measured for both together against d467283
(each column's largest change relative to its own largest value): 2.2e-12 on the paper
examples (P_1_1; lambda 6.9e-13), 3.6e-7 on torque_4 and 1.4e-9 on the tool quaternion's
near-zero components, 1.8e-10 on u of arm-waypoints.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pyarrow as pa
import pytest

from robq_sim.runner import run

#: Wall-time columns: they differ from run to run and are not part of the result.
TIMING = frozenset({"solve_ms", "filter_ms"})


def table_digest(table: pa.Table) -> str:
    """sha256 over the column names and values: numeric and boolean columns as float64
    bytes (little-endian), string columns as their UTF-8 values joined by NUL."""
    h = hashlib.sha256()
    for name in table.column_names:
        if name in TIMING:
            continue
        col = table.column(name)
        h.update(name.encode() + b"\x00")
        if pa.types.is_string(col.type):
            h.update(b"\x00".join(s.encode() for s in col.to_pylist()) + b"\x01")
        else:
            vals = np.asarray(col.to_numpy(zero_copy_only=False), dtype="<f8")
            h.update(vals.tobytes())
    return h.hexdigest()


# (scenario, steps or None for the file's own, seed, noise or None for the file's own)
# -> sha256 of the table. The adversarial runs pin the path where the noise reads the
# filters (the runner's adversary); arm-waypoints runs 260 steps at 0.01 s so that two
# waypoint switches (k = 100, 200) and their exact frame shifts are pinned. Re-pinned
# once (issue 11): the stage cost of a switch row (k = 99, 199) is now measured in the
# frame its bound covers, before the origin moves; no other value changed.
PINNED = {
    ("paper-example1", None, 3, None):
        "8947ad19abb714a86ee30909ab38aedb6cff155374f7426c5025ee32b46f6877",
    ("paper-example2", None, 3, None):
        "dd84a78b1773c9f5d4c299f8920aa453047ee1caf487c7e1b3abbeeebdac8605",
    ("paper-example2", None, 3, "adversarial"):
        "c357eb59197e24f16c984f3907e0de9578e7c41d0d009288db55e31a7357880e",
    ("arm", 60, 3, None):
        "cab6a11decde77990c11a5ce5cc84e7a51f9a2155f4f49e69cd94f971e7de8e9",
    ("arm", 30, 3, "adversarial"):
        "d9bc523a280747ff9a063763a06989bed4c476a8f5d082ee34846c5c700ad273",
    ("arm-waypoints", 260, 3, None):
        "07508bc7b0900a39182ebff069d54ae4bc6e0ae20c4d1b01b592e3a88b6af15a",
}


@pytest.mark.parametrize(("scenario", "steps", "seed", "noise"), list(PINNED))
def test_table_hash_is_pinned(scenario, steps, seed, noise):
    r = run(scenario, seed=seed, steps=steps, noise=noise, figures=False, progress=False)
    assert table_digest(r.table) == PINNED[(scenario, steps, seed, noise)]


def test_digest_sees_one_changed_value():
    # the tamper check: the digest must change when one value of a table changes
    r = run("paper-example2", seed=3, figures=False, progress=False)
    t = r.table
    i = t.column_names.index("xhat_0")
    vals = t.column(i).to_numpy().copy()
    vals[5] = np.nextafter(vals[5], np.inf)  # one ulp
    tampered = t.set_column(i, "xhat_0", pa.array(vals))
    assert table_digest(tampered) != table_digest(t)
    # and not when only a timing column changes
    j = t.column_names.index("solve_ms")
    retimed = t.set_column(j, "solve_ms", pa.array(np.zeros(t.num_rows)))
    assert table_digest(retimed) == table_digest(t)
