"""MuJoCo's C functions called from compiled (numba) code, so that a control period's physics
steps run in one compiled call instead of one Python call per MuJoCo function.

Private to :mod:`robq_sim.plants`. The functions are those of the MuJoCo library the
``mujoco`` package has loaded (the same shared object, opened again by its path, so the same
code and the same global state); their addresses are plain integers (:func:`address`) that a
kernel receives as arguments, and the ``call_*`` intrinsics below call them, so the kernels
stay cacheable (``cache=True`` refuses a kernel that holds a ctypes function as a global).
``mjModel*`` and ``mjData*`` are ``MjModel._address`` and ``MjData._address``. The same
holds for numpy's own OpenBLAS (:func:`robq_sim.cblas.blas_address`: the library numpy's
wheel ships and has loaded), whose BLAS and LAPACK calls, made with numpy's arguments, give
numpy's bits.

The same C functions in the same order on the same memory give the same bits as the calls
through the Python bindings. What the bindings add is an error trap: a ``mju_error`` inside
a binding call becomes ``mujoco.FatalError``, while one inside a compiled call ends the
process through MuJoCo's default handler. The functions called here (``mj_step``,
``mj_step1``, ``mj_step2``, ``mj_jacSite``, ``mj_jacDot``, ``mj_fullM``) raise ``mju_error``
only for an invalid id or when the arena cannot hold a step's stack: the ids are checked
when a plant is built, and a plant's first period after a reset runs through the bindings
(a model whose contact-free step does not fit its arena fails there, and every later
contact-free step needs the same stack; a step that needs contacts returns to the bindings).
Bad numbers are MuJoCo warnings (counted in ``mjData.warning``, which the plants check),
never errors. The plants compare the model's and data's addresses with those they hold
before each compiled call, so a copied plant never steps another object's memory.
"""

from __future__ import annotations

import ctypes
import os
from typing import Any

import mujoco
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from robq_sim.cblas import as_bool, as_f64, as_i64, blas_address, call  # the kernels' C calls

__all__ = ["address", "as_bool", "as_f64", "as_i64", "blas_address", "call", "call_pp", "call_ppp",
           "call_ppppi", "call_pppppi"]

_LIB: ctypes.CDLL | None = None


def _library() -> ctypes.CDLL:
    """The MuJoCo shared object the ``mujoco`` package loaded (opened again: the same one)."""
    global _LIB
    if _LIB is None:
        folder = os.path.dirname(mujoco.__file__)
        names = sorted(n for n in os.listdir(folder) if n.startswith("libmujoco.so"))
        if not names:
            raise OSError(f"no libmujoco.so in {folder}")
        _LIB = ctypes.CDLL(os.path.join(folder, names[-1]))
    return _LIB


def address(name: str) -> int:
    """The address of MuJoCo's C function ``name`` (an int for a kernel's argument)."""
    fn: Any = getattr(_library(), name)
    return int(ctypes.cast(fn, ctypes.c_void_p).value or 0)


def _codegen(kinds: str):  # type: ignore[no-untyped-def]
    """The code of a call of a void C function at an address: ``kinds`` one letter per
    argument, "p" a pointer (passed as an intp address), "i" a C int (passed as an intp)."""

    def codegen(context, builder, signature, llargs):  # type: ignore[no-untyped-def]
        i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p if k == "p" else i32 for k in kinds])
        f = builder.inttoptr(llargs[0], fnty.as_pointer())
        vals = [builder.inttoptr(v, i8p) if k == "p" else builder.trunc(v, i32)
                for k, v in zip(kinds, llargs[1:], strict=True)]
        builder.call(f, vals)
        return context.get_dummy_value()

    return codegen


@intrinsic
def call_pp(typingctx, fn, m, d):  # type: ignore[no-untyped-def]
    """``fn(m, d)``: mj_step, mj_step1, mj_step2, mj_kinematics, mj_comPos."""
    return types.void(fn, m, d), _codegen("pp")


@intrinsic
def call_ppp(typingctx, fn, m, d, a):  # type: ignore[no-untyped-def]
    """``fn(m, d, a)``: mj_fullM."""
    return types.void(fn, m, d, a), _codegen("ppp")


@intrinsic
def call_ppppi(typingctx, fn, m, d, a, b, i):  # type: ignore[no-untyped-def]
    """``fn(m, d, a, b, i)``: mj_jacSite."""
    return types.void(fn, m, d, a, b, i), _codegen("ppppi")


@intrinsic
def call_pppppi(typingctx, fn, m, d, a, b, c, i):  # type: ignore[no-untyped-def]
    """``fn(m, d, a, b, c, i)``: mj_jacDot."""
    return types.void(fn, m, d, a, b, c, i), _codegen("pppppi")
