"""numpy's own BLAS called from compiled (numba) code, for results with numpy's bits; and
the pointer casts that rebuild an array from its address in compiled code.

numpy computes ``x.dot(Q)`` and ``v.dot(w)`` of float64 arrays in its OpenBLAS (the
``scipy_openblas64_`` library its wheel ships and has loaded: :func:`blas_address`), whose
kernels use fused multiply-adds: a loop in compiled code rounds differently. A kernel that
calls the same functions with numpy's arguments on the same numbers gets numpy's bits. The
addresses are plain integers that a kernel takes as arguments, and :func:`call` builds the
intrinsic that calls one, so the kernels stay cacheable (``cache=True`` refuses a kernel
that holds a ctypes function as a global).
"""

from __future__ import annotations

import ctypes
import os

import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

__all__ = ["as_bool", "as_f64", "as_i64", "blas_address", "call"]

_BLAS: ctypes.CDLL | bool | None = False  # False: not looked for yet


def _numpy_blas() -> ctypes.CDLL | None:
    """numpy's own OpenBLAS (the ``scipy_openblas64_`` object its wheel ships and has loaded
    in this process), or None (another build of numpy, another platform)."""
    global _BLAS
    if _BLAS is False:
        _BLAS = None
        folder = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
        try:
            names = [n for n in os.listdir(folder) if n.startswith("libscipy_openblas64_")]
            with open("/proc/self/maps") as fh:
                loaded = fh.read()
        except OSError:
            return None
        names = [n for n in names if os.path.join(folder, n) in loaded]
        if len(names) == 1:
            _BLAS = ctypes.CDLL(os.path.join(folder, names[0]))
    return _BLAS  # type: ignore[return-value]


def blas_address(name: str) -> int | None:
    """The address of ``name`` (e.g. "cblas_dsyrk", "dgesv_") in numpy's own OpenBLAS.

    Its symbols carry the prefix ``scipy_`` and the 64-bit-integer suffix ``64_``.

    Parameters
    ----------
    name : str
        The BLAS or LAPACK function's own name.

    Returns
    -------
    int or None
        The address, or None when that library or the symbol is not there.
    """
    lib = _numpy_blas()
    if lib is None:
        return None
    sym = "scipy_" + (name[:-1] + "_64_" if name.endswith("_") else name + "64_")
    fn = getattr(lib, sym, None)
    return None if fn is None else int(ctypes.cast(fn, ctypes.c_void_p).value or 0)


def call(kinds: str, returns: str = "v"):  # type: ignore[no-untyped-def]
    """An intrinsic ``f(fn, *args)`` calling the C function at address ``fn``.

    Parameters
    ----------
    kinds : str
        One letter per argument: "p" a pointer (an intp address), "i" a C int, "l" a
        64-bit int (intp values), "d" a double.
    returns : str, optional
        "v" (void) or "d" (double).

    Returns
    -------
    intrinsic
        The numba intrinsic.
    """

    @intrinsic
    def f(typingctx, fn, *args):  # type: ignore[no-untyped-def]
        if len(args) == 1 and isinstance(args[0], types.StarArgTuple):
            args = tuple(args[0].types)
        if len(args) != len(kinds):
            return None
        rty = types.void if returns == "v" else types.float64
        sig = rty(fn, types.StarArgTuple.from_types(args))

        def codegen(context, builder, signature, llargs):  # type: ignore[no-untyped-def]
            i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
            lt = {"p": i8p, "i": i32, "l": ir.IntType(64), "d": ir.DoubleType()}
            fnty = ir.FunctionType(ir.VoidType() if returns == "v" else ir.DoubleType(),
                                   [lt[k] for k in kinds])
            fp = builder.inttoptr(llargs[0], fnty.as_pointer())
            vals = []
            for j, k in enumerate(kinds):
                v = builder.extract_value(llargs[1], j)
                vals.append(builder.inttoptr(v, i8p) if k == "p"
                            else builder.trunc(v, i32) if k == "i" else v)
            r = builder.call(fp, vals)
            return context.get_dummy_value() if returns == "v" else r

        return sig, codegen

    return f


def _pointer_codegen(context, builder, signature, llargs):  # type: ignore[no-untyped-def]
    """An address (intp) as the typed pointer of ``signature``'s return type."""
    return builder.inttoptr(llargs[0], context.get_value_type(signature.return_type))


@intrinsic
def as_f64(typingctx, addr):  # type: ignore[no-untyped-def]
    """The address ``addr`` (an int) as a ``double*``, for ``numba.carray``."""
    return types.CPointer(types.float64)(addr), _pointer_codegen


@intrinsic
def as_i64(typingctx, addr):  # type: ignore[no-untyped-def]
    """The address ``addr`` (an int) as an ``int64*``, for ``numba.carray``."""
    return types.CPointer(types.int64)(addr), _pointer_codegen


@intrinsic
def as_bool(typingctx, addr):  # type: ignore[no-untyped-def]
    """The address ``addr`` (an int) as a pointer to numpy bools (one byte), for
    ``numba.carray``."""
    return types.CPointer(types.boolean)(addr), _pointer_codegen
