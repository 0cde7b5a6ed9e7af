"""Pinned sha256 of the trajectory tables of the shipped scenarios (timing columns dropped).

These hashes were recorded from the code before the environment/task/loop reshaping
(issue 13) and pin that the reshaping changed no number: the same seed must give the
same table bit for bit. A change of any value, column name or column order changes the
hash. A deliberate change of the numbers (a new solver path, a new column) must re-pin
them and say why in its commit.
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
        "d94aab7d722e94deffb8c17ec94d6cf9106246dad8cf5442546940c655fcec8f",
    ("paper-example2", None, 3, None):
        "cd1d6425840803ffceb5bb1173847324b80f6d4683df121bd2500e77370b6c6a",
    ("paper-example2", None, 3, "adversarial"):
        "49a383190df017170e7f5bf167bde78017c3c3282ba0a4e4df9d7ac81281b9e5",
    ("arm", 60, 3, None):
        "714f2f4cb2d11990926a6ad0fd0e809e6707f3fd94474845e7de7ff890b86182",
    ("arm", 30, 3, "adversarial"):
        "54b06afac7b0d4680cb3636ec283beb2bc9563dc54b7881a48d60a9165568d18",
    ("arm-waypoints", 260, 3, None):
        "408cb7ed9de6c7aeb1a5c84b49e8186cd7639b6151245ea11fe9f2cbb63f919b",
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
