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
        "68f718d5f08f1075ac4f409420df35efbeec8c82c45730e03a0f9f4918ca648a",
    ("paper-example2", None, 3, None):
        "c5579c7e99fc30d60623bf4972a5a79b37eeac2787f125bd62e98cbb996b4fcf",
    ("paper-example2", None, 3, "adversarial"):
        "69ef8618f131150ceaa426a19821a95214ed99901e82bf9927947b14cb66969b",
    ("arm", 60, 3, None):
        "de92fa0b1c072238474ff01f9fbd4b695bddb8df4f5e54896c4a1bdbfd38c67c",
    ("arm", 30, 3, "adversarial"):
        "1461734b042add2cfc2974f0a0d3d3fbef86820dfe30332294105bbb83dd8a6b",
    ("arm-waypoints", 260, 3, None):
        "a801b8c81b40517e7f5e73a4334068cd94e1ddffe32946ae418c6604b40f8177",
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
