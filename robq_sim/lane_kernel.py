"""The runner's lane step after the environment's, in one compiled call: the loop bank's
filter steps (:func:`robq_sim.sets.filter_kernels.step2_bank`, the same call), each loop's
stage cost, the numbers of the table's row and the next step's controls (the control
kernels' ``control_bank``, the same call) (:meth:`robq_sim.loops.LoopBank.lane_step`).
The filter part and the control part are timed inside the call by the clock
``time.perf_counter`` reads (``clock_gettime(CLOCK_MONOTONIC)``, :func:`clock_address`).

Every step's values sit in two slots, ``a`` (step k: the state, reading and estimate the
row of k records) and ``b = 1 - a`` (step k + 1, written here): the readings are copied
into slot b, the filter steps read slot a's estimates and write slot b's. The stage cost
is :meth:`robq_sim.loops.Loop.stage_cost`'s m = 1 form, ``x.dot(Q).dot(x)`` by numpy's own
``cblas_dgemv`` and ``cblas_ddot`` (:mod:`robq_sim.cblas`, with numpy's arguments: numpy's
bits, which :func:`check` confirms before a bank uses them) plus ``0 + (0 + u r) u``.
"""

from __future__ import annotations

import ctypes

import numpy as np
from numba import boolean, carray, float64, int64

from robq_sim.cblas import as_f64, as_i64, blas_address, call
from robq_sim.control import fast
from robq_sim.kernels import njit
from robq_sim.lane_layout import (
    ROW_BETA,
    ROW_BOUND,
    ROW_CMS,
    ROW_FMS,
    ROW_INSIDE,
    ROW_LAMBDA,
    ROW_P,
    ROW_Q,
    ROW_STAGE,
)
from robq_sim.sets.filter_kernels import BANK_OK, step2_bank
from robq_sim.sets.kernel_layout import OUT_BETA, OUT_P, OUT_Q, OUT_SIZE

control_bank = fast.kernels_module().control_bank

__all__ = ["CONTROLLED", "FN_NAMES", "PACKED", "addresses", "check", "clock_address", "pack",
           "stage_costs", "step", "step_packed"]

#: numpy's BLAS functions :func:`step` calls, in the order of its ``fn``.
FN_NAMES = ("cblas_dgemv", "cblas_ddot")

#: ``st[0]`` after :func:`step` made the filter steps and the row (a control error after
#: them leaves it so)
CONTROLLED = 1

_V = float64[:]
_M = float64[:, :]
_T3 = float64[:, :, :]
_I = int64[:]
_MC = float64[:, ::1]
_T3C = float64[:, :, ::1]
_T4C = float64[:, :, :, ::1]

_gemv = call("iilldplpldpl")
_ddot = call("lplpl", "d")
_clock = call("ip")
_MONOTONIC = 1  # CLOCK_MONOTONIC (Linux)
_ROW, _TRANS = 101, 112  # numpy's arguments for x.dot(Q): Q row-major, transposed


def clock_address() -> int | None:
    """The address of the C library's ``clock_gettime`` (the clock of
    ``time.perf_counter`` on Linux), or None where it is not found."""
    try:
        fn = ctypes.CDLL(None).clock_gettime
    except (OSError, AttributeError):
        return None
    return int(ctypes.cast(fn, ctypes.c_void_p).value or 0) or None


@njit(int64(int64, _I), cache=True)
def _now(clock, ts):  # pragma: no cover - compiled
    """CLOCK_MONOTONIC in ns."""
    _clock(clock, _MONOTONIC, ts.ctypes.data)
    return ts[0] * 1_000_000_000 + ts[1]


def addresses() -> np.ndarray | None:
    """The addresses of :data:`FN_NAMES` in numpy's own BLAS (int64), or None where one is
    not found."""
    addr = [blas_address(n) for n in FN_NAMES]
    if not all(addr):
        return None
    return np.array(addr, dtype=np.int64)


@njit("void(int64[:], float64[:, :, :], float64[:], float64[:, :], float64[:, :], float64[:], "
      "float64[:])", cache=True)
def stage_costs(fn, Q, r00, X, U, work, out):  # pragma: no cover - compiled
    """out[j] = X[j]' Q[j] X[j] + (0 + (0 + u r00[j]) u), u = U[j, 0]: ``x.dot(Q).dot(x)``
    as numpy computes it (``cblas_dgemv`` row-major transposed into ``work``, then
    ``cblas_ddot``) for n = 2, m = 1."""
    for j in range(X.shape[0]):
        x = X[j]
        _gemv(fn[0], _ROW, _TRANS, 2, 2, 1.0, Q[j].ctypes.data, 2, x.ctypes.data, 1, 0.0,
              work.ctypes.data, 1)
        u = U[j, 0]
        out[j] = _ddot(fn[1], 2, work.ctypes.data, 1, x.ctypes.data, 1) + (0.0 + (0.0 + u * r00[j]) * u)


@njit(int64(_T3, _T3, _T3, _T3, _V, float64, float64, _T3C, _T3C, _T4C, _T3C, _T4C, _T3C, _T3C,
            _T3, _V, _I, _V, _V, _MC, _MC, int64, _I, _I, _V, int64, _M, _M, _T3, _M, _M,
            boolean), cache=True)
def step(A, B, C, W, lim, cover, inside_limit, Xr, Yr, Vr, xr, Pr, Fr, Cr, Q, r00, fn, work,
         stages, packs, cstates, clock, ts, st, tprev, a, X1, Y1, V1, hold_row, srow,
         control):  # pragma: no cover - compiled
    """The bank's filter steps after u(k) into slot b = 1 - a, then row k's numbers and,
    with ``control``, the controls at k + 1.

    Slot a of the rings holds step k: Xr, Yr, Vr its x, y, V; xr, Pr its estimate; Fr the
    filter step into it; Cr the control call at k (u(k) = Cr[a, :, 9:9 + m]). X1, Y1, V1
    (the environment's x(k + 1), y(k + 1), V(k + 1)) are copied into slot b;
    ``step2_bank`` steps every loop from slot a's estimate into slot b's (Fr[b] its output
    rows). Where it returns BANK_OK, row k's numbers follow: ``stages`` the stage costs of
    x(k + 1) and u(k); per loop j, ``hold_row[j]`` x(k), y(k), xhat(k), P(k), W(k), V(k)
    and u(k) entry by entry (the table writer's order) and ``srow[j]`` the ROW_* scalars,
    the filter and control ms of step k from ``tprev``. Then, with ``control``,
    ``control_bank(packs, Pr[b], xr[b], cstates, Cr[b])``: the controls at k + 1 from the
    new estimates (W fixed). ``st``: [CONTROLLED once the row is written, the control
    call's count of unclean loops, the filter part's ns, the control part's ns]; ``tprev``
    becomes this call's (filter ms, control ms) per loop. Returns step2_bank's code
    (nothing of the row written unless BANK_OK)."""
    st[0] = 0
    st[1] = 0
    t0 = _now(clock, ts)
    b = 1 - a
    L = X1.shape[0]
    U = Cr[a, :, 9:10]  # m = 1 (the bank uses this step only then)
    Xr[b, :, :] = X1
    Yr[b, :, :] = Y1
    Vr[b, :, :, :] = V1
    code = step2_bank(A, B, U, Pr[a], xr[a], W, C, Vr[b], Yr[b], Xr[b], lim, cover, inside_limit,
                      Fr[b], xr[b], Pr[b])
    if code != BANK_OK:
        return code
    stage_costs(fn, Q, r00, Xr[b], U, work, stages)
    p = Y1.shape[1]
    for j in range(L):
        row = hold_row[j]
        i = 0
        for c in range(2):
            row[i] = Xr[a, j, c]
            i += 1
        for c in range(p):
            row[i] = Yr[a, j, c]
            i += 1
        for c in range(2):
            row[i] = xr[a, j, c]
            i += 1
        for r in range(2):
            for c in range(2):
                row[i] = Pr[a, j, r, c]
                i += 1
        for r in range(2):
            for c in range(2):
                row[i] = W[j, r, c]
                i += 1
        for r in range(p):
            for c in range(p):
                row[i] = Vr[a, j, r, c]
                i += 1
        row[i] = Cr[a, j, 9]
        f = Fr[a, j]
        s = srow[j]
        s[ROW_P] = f[OUT_P]
        s[ROW_Q] = f[OUT_Q]
        s[ROW_BETA] = f[OUT_BETA]
        s[ROW_INSIDE] = f[OUT_SIZE + 1]
        s[ROW_LAMBDA] = Cr[a, j, 2]
        s[ROW_BOUND] = Cr[a, j, 8]
        s[ROW_STAGE] = stages[j]
        s[ROW_FMS] = tprev[0]
        s[ROW_CMS] = tprev[1]
    t1 = _now(clock, ts)
    st[2] = t1 - t0
    tprev[0] = st[2] * 1e-6 / L
    st[0] = CONTROLLED
    if control:
        st[1] = control_bank(packs, Pr[b], xr[b], cstates, Cr[b])
        st[3] = _now(clock, ts) - t1
        tprev[1] = st[3] * 1e-6 / L
    return code


#: :func:`step`'s arguments that stay while a lane runs, in its order: the arrays
#: :func:`step_packed` rebuilds from ``addr`` and ``shape`` (their dimensions), then the
#: floats (``fval``) and the int (``ival``)
PACKED = (("A", 3), ("B", 3), ("C", 3), ("W", 3), ("lim", 1), ("Xr", 3), ("Yr", 3), ("Vr", 4),
          ("xr", 3), ("Pr", 4), ("Fr", 3), ("Cr", 3), ("Q", 3), ("r00", 1), ("fn", 1),
          ("work", 1), ("stages", 1), ("packs", 2), ("cstates", 2), ("ts", 1), ("st", 1),
          ("tprev", 1), ("wsrc", 1))
_INTS = frozenset({"fn", "ts", "st", "wsrc"})


def pack(arrays: dict[str, np.ndarray], cover: float, inside_limit: float,
         clock: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """:func:`step_packed`'s tables: (addr, shape, fval, ival, the arrays they address:
    keep them alive). Every array must be C-ordered float64 (int64 for fn, ts, st) of
    :data:`PACKED`'s dimensions.

    Parameters
    ----------
    arrays : dict
        :data:`PACKED`'s arrays by name.
    cover, inside_limit : float
        :func:`step`'s floats.
    clock : int
        The address of ``clock_gettime``.

    Returns
    -------
    tuple
        The tables and the arrays.

    Raises
    ------
    TypeError
        When an array is not C-ordered or not of its dtype or dimensions.
    """
    held = []
    for name, ndim in PACKED:
        a = arrays[name]
        dt = np.int64 if name in _INTS else np.float64
        if not (type(a) is np.ndarray and a.flags.c_contiguous and a.dtype == dt and a.ndim == ndim):
            raise TypeError(f"{name}: expected a C-ordered {np.dtype(dt).name} {ndim}-D array, "
                            f"found {type(a).__name__} {getattr(a, 'dtype', '')} "
                            f"{getattr(a, 'shape', '')}")
        held.append(a)
    addr = np.array([a.ctypes.data for a in held], dtype=np.int64)
    shape = np.zeros((len(held), 4), dtype=np.int64)
    for i, a in enumerate(held):
        shape[i, :a.ndim] = a.shape
    return addr, shape, np.array([cover, inside_limit]), np.array([clock], dtype=np.int64), held


@njit(int64(int64, _M, _M, _T3, _M, _M, boolean, _I, int64[:, :], _V, _I), cache=True)
def step_packed(a, X1, Y1, V1, hold_row, srow, control, addr, shape, fval,
                ival):  # pragma: no cover - compiled
    """:func:`step` with its fixed arguments packed (:func:`pack`): the same call on the
    same memory, 11 arguments instead of 32. With ``control``, W(k + 1) must still be the
    W the packs were made for: each loop's W (``wsrc``: the addresses of the schedule's
    own (2, 2) arrays) is compared with W entry by entry, by its bits (as the bank
    compares their bytes); where one differs, no control is decided and ``st[4]`` is 1."""
    s = shape
    A = carray(as_f64(addr[0]), (s[0, 0], s[0, 1], s[0, 2]))
    B = carray(as_f64(addr[1]), (s[1, 0], s[1, 1], s[1, 2]))
    C = carray(as_f64(addr[2]), (s[2, 0], s[2, 1], s[2, 2]))
    W = carray(as_f64(addr[3]), (s[3, 0], s[3, 1], s[3, 2]))
    lim = carray(as_f64(addr[4]), (s[4, 0],))
    Xr = carray(as_f64(addr[5]), (s[5, 0], s[5, 1], s[5, 2]))
    Yr = carray(as_f64(addr[6]), (s[6, 0], s[6, 1], s[6, 2]))
    Vr = carray(as_f64(addr[7]), (s[7, 0], s[7, 1], s[7, 2], s[7, 3]))
    xr = carray(as_f64(addr[8]), (s[8, 0], s[8, 1], s[8, 2]))
    Pr = carray(as_f64(addr[9]), (s[9, 0], s[9, 1], s[9, 2], s[9, 3]))
    Fr = carray(as_f64(addr[10]), (s[10, 0], s[10, 1], s[10, 2]))
    Cr = carray(as_f64(addr[11]), (s[11, 0], s[11, 1], s[11, 2]))
    Q = carray(as_f64(addr[12]), (s[12, 0], s[12, 1], s[12, 2]))
    r00 = carray(as_f64(addr[13]), (s[13, 0],))
    fn = carray(as_i64(addr[14]), (s[14, 0],))
    work = carray(as_f64(addr[15]), (s[15, 0],))
    stages = carray(as_f64(addr[16]), (s[16, 0],))
    packs = carray(as_f64(addr[17]), (s[17, 0], s[17, 1]))
    cstates = carray(as_f64(addr[18]), (s[18, 0], s[18, 1]))
    ts = carray(as_i64(addr[19]), (s[19, 0],))
    st = carray(as_i64(addr[20]), (s[20, 0],))
    tprev = carray(as_f64(addr[21]), (s[21, 0],))
    wsrc = carray(as_i64(addr[22]), (s[22, 0],))
    st[4] = 0
    if control:
        Wbits = carray(as_i64(addr[3]), (s[3, 0], 4))
        for j in range(wsrc.shape[0]):
            Wj = carray(as_i64(wsrc[j]), (4,))
            for i in range(4):
                if Wj[i] != Wbits[j, i]:
                    control = False
        if not control:
            st[4] = 1
    return step(A, B, C, W, lim, fval[0], fval[1], Xr, Yr, Vr, xr, Pr, Fr, Cr, Q, r00, fn, work,
                stages, packs, cstates, ival[0], ts, st, tprev, a, X1, Y1, V1, hold_row, srow,
                control)


def check(fn: np.ndarray, cases: int = 64, seed: int = 0) -> bool:
    """Whether :func:`stage_costs` with the addresses ``fn`` gives numpy's own
    ``float(x.dot(Q).dot(x)) + (0.0 + (0.0 + u r) u)`` to the bit on ``cases`` random
    cases (symmetric and general Q, entries over 16 decades): another BLAS build, or
    arguments other than numpy's, would differ in some of them.

    Parameters
    ----------
    fn : ndarray
        The addresses of :data:`FN_NAMES`.
    cases : int, optional
        The number of random cases.
    seed : int, optional
        Their seed.

    Returns
    -------
    bool
        True when every case agrees.
    """
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((cases, 2)) * 10.0 ** rng.uniform(-8, 8, (cases, 1))
    M = rng.standard_normal((cases, 2, 2))
    Q = np.where(np.arange(cases)[:, None, None] % 2 == 0, M @ M.transpose(0, 2, 1), M)
    Q = np.ascontiguousarray(Q * 10.0 ** rng.uniform(-4, 4, (cases, 1, 1)))
    r00 = rng.uniform(0.0, 2.0, cases)
    U = rng.standard_normal((cases, 1))
    got = np.empty(cases)
    stage_costs(fn, Q, r00, X, U, np.empty(2), got)
    want = [float(x.dot(q).dot(x)) + (0.0 + (0.0 + float(u[0]) * r) * float(u[0]))
            for x, q, r, u in zip(X, Q, r00.tolist(), U, strict=True)]
    return bool(np.array_equal(got.view(np.int64), np.array(want).view(np.int64)))
