"""Per-step shortcuts against the general paths they stand for: the noise factors cached
per value, the n = 2 membership closed form, the columnar table recorder against a
row-dict conversion, one-point draws in scalars, and scalar twins of numpy's products."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest
from table_helpers import assert_same_column, assert_same_table

from robq_sim.linalg import sqrt_factor
from robq_sim.noise import NoiseModel
from robq_sim.output.table import TrajectoryRecorder, _column_rank
from robq_sim.sets.ellipsoid import Ellipsoid, closed_form_2x2


# --------------------------------------------------------------------------- noise factors
def test_cached_factor_gives_the_uncached_draws():
    # the same seed through the cache and through sqrt_factor every step: identical bits
    W = np.array([[9.0, 1.0], [1.0, 25.0]])
    nm = NoiseModel("uniform")
    r1, r2 = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(50):
        a = nm.w(r1, W)
        L = sqrt_factor(W)
        from robq_sim.sets.ellipsoid import sample_ball

        b = L @ sample_ball(r2, 2, 1, "uniform")[0]
        assert a.tobytes() == b.tobytes()


def test_cached_factor_follows_a_changed_value():
    # a bound mutated in place (same object) or a schedule's new matrix is refactored
    nm = NoiseModel("uniform")
    W = np.diag([4.0, 9.0])
    L1 = nm.factor(W)
    W[0, 0] = 16.0
    L2 = nm.factor(W)
    np.testing.assert_array_equal(L2 @ L2.T, W)  # exact here: diagonal
    assert not np.array_equal(L1, L2)
    for k in range(100):  # many distinct values: the cache stays bounded and correct
        Wk = (1.0 + k) * np.eye(2)
        np.testing.assert_array_equal(nm.factor(Wk), sqrt_factor(Wk))
    assert len(nm._factors) <= 32
    with pytest.raises(ValueError):
        nm.factor(W)[0, 0] = 1.0  # the cached factor is read-only


# --------------------------------------------------------------------------- 2x2 membership
def _general(e: Ellipsoid, pts: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """The general path's verdict, point by point (LAPACK's triangular solve of several
    right-hand sides may round differently from that of one, so a batch could differ
    from itself point by point within round-off of the boundary)."""
    d = np.atleast_2d(pts) - e.center
    return np.array([e._mahalanobis_rows(d[i : i + 1], rtol, small=False)[0] <= 1.0 + rtol
                     for i in range(d.shape[0])])


def _shape(rng, cond, scale):
    th = rng.uniform(0.0, math.pi)
    U = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    S = (U * np.array([scale, scale / cond])) @ U.T
    return 0.5 * (S + S.T), U


def _cases(seed: int, count: int):
    """(S, points) pairs: random and adversarial shapes (condition numbers to 1e17, scales
    1e-150..1e150, flat rank-one, pivots near the definiteness threshold, a zero
    diagonal), points at random radii and within 1e-17..1e-8 of the boundary."""
    rng = np.random.default_rng(seed)
    for i in range(count):
        pick = i % 5
        scale = 10 ** rng.uniform(-150, 150)
        if pick == 0:
            S, U = _shape(rng, 10 ** rng.uniform(0, 17), scale)
        elif pick == 1:  # exactly flat: rank one
            a, b = rng.standard_normal(2)
            S = scale * np.array([[a * a, a * b], [a * b, b * b]])
        elif pick == 2:  # correlation 1 - k eps: pivots about the threshold 2 n eps
            rho = math.sqrt(max(1.0 - rng.uniform(0.0, 64.0) * np.finfo(float).eps, 0.0))
            d0, d1 = scale * 10 ** rng.uniform(-3, 3), scale * 10 ** rng.uniform(-3, 3)
            S = np.array([[d0, rho * math.sqrt(d0 * d1)], [rho * math.sqrt(d0 * d1), d1]])
        elif pick == 3:  # a zero diagonal entry (flat along an axis)
            S = np.diag([scale, 0.0]) if rng.uniform() < 0.5 else np.diag([0.0, scale])
        else:
            S, U = _shape(rng, 10 ** rng.uniform(0, 6), scale)
        c = rng.standard_normal(2) * math.sqrt(scale)
        w, V = np.linalg.eigh(S)
        Lf = V * np.sqrt(np.clip(w, 0.0, None))
        s = rng.standard_normal((8, 2))
        s /= np.linalg.norm(s, axis=1, keepdims=True)
        r = (1.0 + 1e-9) * (1.0 + rng.choice([-1.0, 1.0], 8) * 10 ** rng.uniform(-17, -8, 8))
        r[:2] = rng.uniform(0.0, 2.0, 2)
        pts = c + (s * np.sqrt(r)[:, None]) @ Lf.T
        pts[7] = c + rng.standard_normal(2) * math.sqrt(scale)  # off a flat range, mostly
        yield Ellipsoid.trusted(c, S), pts


def test_closed_form_2x2_agrees_with_the_general_path():
    unsure = raw_disagree = 0
    for e, pts in _cases(0, 4000):
        gen = _general(e, pts)
        many = e.contains(pts)
        one = np.array([e.contains(p) for p in pts])
        assert np.array_equal(many, gen), (e.shape, pts)
        assert np.array_equal(one, gen), (e.shape, pts)
        S = e.shape
        for p, g in zip(pts - e.center, gen, strict=True):
            v = closed_form_2x2(S[0, 0], S[0, 1], S[1, 1], p[0], p[1], 1.0 + 1e-9)
            unsure += v is None
            # the closed form without its certainty test (pivot and value bands)
            if S[0, 0] > 0 and S[1, 1] > 0:
                l00 = math.sqrt(S[0, 0])
                l10 = S[0, 1] / l00
                piv = S[1, 1] - l10 * l10
                if piv > 4 * np.finfo(float).eps * S[1, 1]:
                    z0 = p[0] / l00
                    z1 = (p[1] - l10 * z0) / math.sqrt(piv)
                    raw_disagree += (z0 * z0 + z1 * z1 <= 1.0 + 1e-9) != g
    # the cases reach the bands (the test is not vacuous), and without them the closed
    # form would disagree with the general path on some of these points
    assert unsure > 100
    assert raw_disagree > 0


def test_closed_form_2x2_on_special_points():
    e = Ellipsoid(np.array([1.0, -2.0]), np.array([[4.0, 1.0], [1.0, 2.0]]))
    assert e.contains(e.center)
    assert not e.contains(np.array([np.nan, 0.0]))
    assert not e.contains(np.array([np.inf, 0.0]))
    assert e.contains(np.array([[np.nan, 0.0], [1.0, -2.0]])).tolist() == [False, True]
    # mahalanobis_sq of a well-conditioned shape: the closed form, to round-off
    d = np.array([0.3, -0.4])
    ref = float(d @ np.linalg.solve(e.shape, d))
    assert e.mahalanobis_sq(e.center + d) == pytest.approx(ref, rel=1e-14)


# --------------------------------------------------------------------------- table recorder
def _reference_table(rows: list[dict]) -> pa.Table:
    """A row-dict recorder, the reference for the columnar one (flatten each row, one list per
    column, convert once by the kind of each column's first value)."""
    columns: dict[str, list] = {}
    n = 0
    for row in rows:
        flat: dict = {}
        for key, val in row.items():
            if isinstance(val, np.ndarray):
                if val.ndim == 1:
                    for i, v in enumerate(val):
                        flat[f"{key}_{i}"] = float(v)
                else:
                    for i in range(val.shape[0]):
                        for j in range(val.shape[1]):
                            flat[f"{key}_{i}_{j}"] = float(val[i, j])
            else:
                flat[key] = val
        for key in flat:
            if key not in columns:
                columns[key] = [None] * n
        for key, col in columns.items():
            col.append(flat.get(key))
        n += 1
    arrays = {}
    for key in sorted(columns, key=_column_rank):
        col = columns[key]
        sample = next((v for v in col if v is not None), None)
        if isinstance(sample, str):
            arrays[key] = pa.array(col, type=pa.string())
        elif isinstance(sample, (bool, np.bool_)):
            arrays[key] = pa.array([None if v is None else bool(v) for v in col], type=pa.bool_())
        elif isinstance(sample, (int, np.integer)) and not isinstance(sample, bool):
            arrays[key] = pa.array(col, type=pa.int64())
        else:
            arrays[key] = pa.array([math.nan if v is None else float(v) for v in col],
                                   type=pa.float64())
    return pa.table(arrays)


def _random_rows(rng, count):
    rows = []
    for k in range(count):
        n = int(rng.integers(1, 4))  # loops of different sizes: families grow
        row = {"axis": str(rng.choice(["X", "Y", "x"])), "k": k, "t": 0.01 * k,
               "x": rng.standard_normal(n), "P": rng.standard_normal((n, n)),
               "contained": bool(rng.uniform() < 0.5), "p": float(rng.standard_normal()),
               "extra_i": int(rng.integers(0, 9)), "extra_f": rng.standard_normal()}
        if rng.uniform() < 0.3:
            row["p"] = None
            row["contained"] = None
            row["extra_i"] = None
        if rng.uniform() < 0.2:
            row["late"] = float(k)  # a column that appears late and is missing sometimes
        if rng.uniform() < 0.2:  # mixed kinds: kept raw, converted by the first value's kind
            row["mixed_b"] = [0, 2, 1.5, np.float32(0.0)][int(rng.integers(0, 4))]
            row["mixed_f"] = [1, True, np.float32(0.25), np.int16(-3)][int(rng.integers(0, 4))]
        if k == 0:
            row["only_first"] = np.int32(3)
            row["flag"] = np.bool_(True)
            row["mixed_b"] = False
            row["mixed_f"] = 0.5
        rows.append(row)
    return rows


@pytest.mark.parametrize("seed", range(6))
def test_columnar_recorder_matches_the_row_dict_conversion(seed):
    rng = np.random.default_rng(seed)
    rows = _random_rows(rng, int(rng.integers(1, 300)))
    rec = TrajectoryRecorder(capacity=int(rng.integers(1, 8)))  # grows several times
    for row in rows:
        rec.append(row)
    got, ref = rec.table(), _reference_table(rows)
    assert_same_table(got, ref)


@pytest.mark.parametrize("seed", range(4))
def test_rows_with_shared_values_match_the_row_by_row_conversion(seed):
    # append_rows(rows, shared) stores a step's shared values (a plant's extras) once for
    # all its rows: the table must be the one of {**row, **shared} row by row, column
    # order (of first appearance) included; a shared key that a row also has (which the
    # merge overrides in place) takes the row-by-row path
    rng = np.random.default_rng(100 + seed)
    rec = TrajectoryRecorder(capacity=int(rng.integers(1, 5)))  # grows inside a step too
    merged = []
    for k in range(int(rng.integers(1, 80))):
        rows = _random_rows(rng, int(rng.integers(1, 4)))
        for row in rows:
            row["k"] = k
        shared = {"tool": rng.standard_normal(3), "flag_s": bool(rng.uniform() < 0.5),
                  "count": int(rng.integers(0, 5)), "r_mm": float(rng.uniform())}
        if rng.uniform() < 0.2:
            shared["quat"] = rng.standard_normal(int(rng.integers(3, 5)))  # shapes change
        if rng.uniform() < 0.1:
            shared["p"] = 2.5  # overlaps a row key
        if rng.uniform() < 0.1:
            shared = {}
        rec.append_rows(rows, shared)
        merged.extend({**row, **shared} for row in rows)
    got, ref = rec.table(), _reference_table(merged)
    assert_same_table(got, ref)


_LAYOUT = ("axis", "k", "x", "P", "p", "flag", "late")


@pytest.mark.parametrize("seed", range(4))
def test_rows_of_one_layout_match_the_row_by_row_conversion(seed):
    # append_layout stores a known layout's values by the columns of its last row; a value
    # whose kind or shape changed (arrays of another size, None, a scalar where an array
    # was, a bool where a float was) takes the general path: the table must still be the
    # one of the merged rows converted row by row
    rng = np.random.default_rng(200 + seed)
    rec = TrajectoryRecorder(capacity=int(rng.integers(1, 5)))
    merged = []
    for k in range(int(rng.integers(1, 120))):
        rows = []
        for _ in range(int(rng.integers(1, 4))):
            n = 2 if rng.uniform() < 0.8 else int(rng.integers(1, 4))
            vals = [str(rng.choice(["X", "Y"])), k, rng.standard_normal(n),
                    rng.standard_normal((n, n)), float(rng.standard_normal()),
                    bool(rng.uniform() < 0.5), None]
            u = rng.uniform()
            if u < 0.05:
                vals[2] = 1.5  # a scalar where the array was
            elif u < 0.1:
                vals[4] = None
            elif u < 0.15:
                vals[4] = True  # a bool in a float column
            elif u < 0.2:
                vals[6] = float(k)
            rows.append(vals)
        shared = {"tool": rng.standard_normal(3), "count": int(rng.integers(0, 5))}
        if rng.uniform() < 0.1:
            shared = {"p": 1.0}  # overlaps the layout
        rec.append_layout(_LAYOUT, rows, shared)
        merged.extend({**dict(zip(_LAYOUT, vals, strict=True)), **shared} for vals in rows)
    got, ref = rec.table(), _reference_table(merged)
    assert_same_table(got, ref)


@pytest.mark.parametrize("seed", range(4))
def test_shared_values_of_the_same_keys_changing_kind_match_the_row_by_row_conversion(seed):
    # the shared values' columns are remembered for the keys of the last call: a value of
    # the same key whose shape or kind changed (an array of another size, None, a bool
    # where an int was) takes the general path, and a grown buffer forgets the columns
    rng = np.random.default_rng(300 + seed)
    rec = TrajectoryRecorder(capacity=int(rng.integers(1, 5)))
    merged = []
    for k in range(int(rng.integers(40, 120))):
        rows = [[str(rng.choice(["X", "Y"])), k, rng.standard_normal(2),
                 rng.standard_normal((2, 2)), float(rng.standard_normal()),
                 bool(rng.uniform() < 0.5), None] for _ in range(int(rng.integers(1, 4)))]
        shared = {"tool": rng.standard_normal(3), "count": int(rng.integers(0, 5)),
                  "r_mm": float(rng.uniform())}
        u = rng.uniform()
        if u < 0.1:
            shared["tool"] = rng.standard_normal(4)  # another shape under the same key
        elif u < 0.2:
            shared["count"] = None
        elif u < 0.3:
            shared["r_mm"] = int(rng.integers(0, 3))  # another kind, stored as a float
        rec.append_layout(_LAYOUT, rows, shared)
        merged.extend({**dict(zip(_LAYOUT, vals, strict=True)), **shared} for vals in rows)
    got, ref = rec.table(), _reference_table(merged)
    assert got.column_names == ref.column_names
    assert got.schema == ref.schema
    for name in ref.column_names:
        a, b = got.column(name), ref.column(name)
        assert a.is_null().to_pylist() == b.is_null().to_pylist(), name
        if pa.types.is_floating(b.type):
            assert a.to_numpy().tobytes() == b.to_numpy().tobytes(), name
        else:
            assert a.to_pylist() == b.to_pylist(), name


def test_columnar_recorder_fails_as_the_conversion_does_on_unconvertible_kinds():
    rows = [{"m": 1.5}, {"m": "text"}]
    rec = TrajectoryRecorder()
    for row in rows:
        rec.append(row)
    with pytest.raises(ValueError, match="could not convert"):
        _reference_table(rows)
    with pytest.raises(ValueError, match="could not convert"):
        rec.table()


def test_columnar_recorder_refuses_a_name_collision():
    rec = TrajectoryRecorder()
    rec.append({"x": np.zeros(2)})
    with pytest.raises(ValueError, match="x_0"):
        rec.append({"x_0": 1.0})
    with pytest.raises(ValueError, match="at most 2-D"):
        TrajectoryRecorder().append({"z": np.zeros((1, 1, 1))})


# --------------------------------------------------------------------------- one draw
@pytest.mark.parametrize("kind", ["uniform", "boundary"])
@pytest.mark.parametrize("n", [1, 2])
def test_one_draw_in_scalars_gives_the_array_path_bits(n, kind):
    # the scalar path for count = 1 against the array path (count = 2 draws the same
    # stream: row 0 of a (2, n) normal draw is the (1, n) draw, and so on for the radii)
    from robq_sim.sets.ellipsoid import sample_ball

    for seed in range(300):
        a = sample_ball(np.random.default_rng(seed), n, 1, kind)
        rng = np.random.default_rng(seed)
        d = rng.standard_normal((1, n))
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        if kind == "uniform":
            d = d * rng.random((1, 1)) ** (1.0 / n)
        assert a.shape == (1, n) and a.tobytes() == d.tobytes()


@pytest.mark.parametrize("kind", ["uniform", "boundary", "truncated-gaussian"])
@pytest.mark.parametrize("n", [1, 2, 3])
def test_one_point_gives_the_bits_and_the_stream_of_a_one_row_draw(n, kind):
    # sample_ball_point (the noise model's draw) against row 0 of sample_ball(count=1) on
    # the array path (count = 2 of the same stream: see above): the same bits, and the
    # stream left where that draw leaves it (the next draws agree)
    from robq_sim.sets.ellipsoid import sample_ball, sample_ball_point

    for seed in range(200):
        r1, r2 = np.random.default_rng(seed), np.random.default_rng(seed)
        a = sample_ball_point(r1, n, kind)
        if kind == "truncated-gaussian" or n > 2:
            b = sample_ball(r2, n, 1, kind)[0]
        else:
            d = r2.standard_normal((1, n))
            d = d / np.linalg.norm(d, axis=1, keepdims=True)
            if kind == "uniform":
                d = d * r2.random((1, 1)) ** (1.0 / n)
            b = d[0]
        assert a.shape == (n,) and a.tobytes() == b.tobytes()
        assert r1.random() == r2.random()


def test_columnar_recorder_truncates_to_whole_rows():
    # an interrupted run keeps its whole steps: the rows after the cut read as never written
    rng = np.random.default_rng(11)
    rows = _random_rows(rng, 40)
    rec = TrajectoryRecorder(capacity=4)
    for row in rows:
        rec.append(row)
    rec.truncate(25)
    assert rec.rows == 25
    got, ref = rec.table(), _reference_table(rows[:25])
    # the reference built from 25 rows lacks columns that first appear later; compare the
    # columns it has, and the later ones are all missing in the truncated table
    for name in got.column_names:
        a = got.column(name)
        if name in ref.column_names:
            assert_same_column(a, ref.column(name), name)
        else:
            vals = a.to_pylist()
            assert all(v is None or (isinstance(v, float) and math.isnan(v)) for v in vals), name
    rec.append(rows[0])  # appending after a cut writes row 25 afresh
    assert rec.rows == 26 and rec.table().column("k").to_pylist()[-1] == rows[0]["k"]


# --------------------------------------------------------------------------- scalar twins
def test_python_float_square_is_numpys_float64_square():
    # the joint-servo IK's residuals square Python floats where numpy would square
    # float64 scalars: both are the C library's pow, so the bits agree (x * x does
    # not: it differs in the last bit for about 0.1% of values)
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.standard_normal(20000) * s for s in (1e-12, 1e-6, 1.0, 1e6, 1e150)])
    a = np.array([np.float64(v) ** 2 for v in x])
    b = np.array([v ** 2 for v in x.tolist()])
    assert a.tobytes() == b.tobytes()


def test_norm_as_sqrt_of_dot_is_numpys_norm():
    # the tracker, the servo's reach test and the IK step cap take |x| as sqrt(x . x):
    # numpy's norm of a real vector is that expression, to the bit
    import math

    rng = np.random.default_rng(6)
    for _ in range(2000):
        v = rng.standard_normal(int(rng.integers(1, 7))) * 10.0 ** rng.uniform(-9, 9)
        assert math.sqrt(v.dot(v)) == float(np.linalg.norm(v))


def test_one_entry_products_in_floats_are_numpys():
    # m = 1 stage costs and p = 1 noise draws multiply in floats where numpy's (1,) @ (1, 1)
    # and (1, 1) @ (1,) products are dots of one entry, 0 + a b: the same bits, the sign
    # of a zero included (numpy's + 0 turns -0 into +0)
    import math

    from robq_sim.loops import Loop, LoopModel
    from robq_sim.noise import NoiseModel
    from robq_sim.systems import DiscreteSystem

    rng = np.random.default_rng(7)
    sys_ = DiscreteSystem(np.eye(2), np.ones((2, 1)), np.array([[1.0, 0.0]]))
    specials = [0.0, -0.0, 5e-324, -5e-324, 1e-200]
    for i in range(3000):
        u0 = specials[i] if i < len(specials) else float(rng.standard_normal() * 10 ** rng.uniform(-6, 6))
        R = np.array([[abs(float(rng.standard_normal())) * 10 ** rng.uniform(-6, 6)]])
        Q = np.diag(rng.uniform(0.1, 2.0, 2))
        lp = Loop(LoopModel("X", sys_, Q, R, lambda k: np.eye(2)), None, None)  # type: ignore[arg-type]
        x, u = rng.standard_normal(2), np.array([u0])
        got, want = lp.stage_cost(x, u), float(x @ Q @ x + u @ R @ u)
        assert got == want and math.copysign(1.0, got) == math.copysign(1.0, want)
    for kind in ("uniform", "boundary"):
        nm = NoiseModel(kind)
        for seed in range(300):
            V = np.array([[float(rng.uniform(1e-8, 1e3))]])
            a = nm.v(np.random.default_rng(seed), V)
            from robq_sim.sets.ellipsoid import sample_ball_point

            b = nm.factor(V) @ sample_ball_point(np.random.default_rng(seed), 1, kind)
            assert a.shape == (1,) and a.tobytes() == b.tobytes()
