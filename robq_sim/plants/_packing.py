"""A compiled kernel's fixed buffers packed into address tables, so that a call from Python
unboxes four small arrays instead of one argument per buffer (numba's dispatch costs about
60 ns of CPU per argument).

Private to :mod:`robq_sim.plants`. The kernel that takes the tables rebuilds each buffer
with ``numba.carray`` from its address (:func:`robq_sim.plants._mjc.as_f64` and its
siblings) and calls the unpacked kernel with them: the same call on the same memory, so the
same bits. The arrays stay referenced by the :class:`Packed` that holds their addresses.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from robq_sim.arrays import Array

__all__ = ["Packed", "pack"]


class Packed(NamedTuple):
    """A packed kernel's tables and the arrays whose addresses ``ptr`` holds, by name."""

    ptr: Array  #: (n,) int64: the arrays' data addresses
    shape: Array  #: (n, 2) int64: their shapes (a 1-D array's second entry 0)
    ival: Array  #: int64: the integer (and boolean, 0 or 1) arguments
    fval: Array  #: float64: the float arguments
    arrays: dict[str, Array]


def pack(kernel: Any, skip: int, args: Sequence[Any], arrays: Sequence[str],
         ints: Sequence[str], floats: Sequence[str]) -> Packed:
    """``kernel``'s arguments after its first ``skip`` (``args``, in its order) as tables.

    Parameters
    ----------
    kernel : numba dispatcher
        The unpacked kernel (its Python function names the arguments).
    skip : int
        The arguments the caller passes itself, before ``args``.
    args : sequence
        The values of the arguments after them.
    arrays, ints, floats : sequence of str
        The arguments that go into ``ptr`` and ``shape``, ``ival`` and ``fval``, in the
        orders the packed kernel reads them.

    Returns
    -------
    Packed
        The tables.

    Raises
    ------
    TypeError
        When an array of ``arrays`` is not a C-contiguous 1-D or 2-D float64, int64 or bool
        array (the packed kernel could not address it as one block).
    """
    names = list(inspect.signature(kernel.py_func).parameters)[skip:]
    given = dict(zip(names, args, strict=True))
    held = []
    for name in arrays:
        a = given[name]
        if not (type(a) is np.ndarray and a.flags.c_contiguous and a.ndim in (1, 2)
                and a.dtype in (np.float64, np.int64, np.bool_)):
            raise TypeError(f"{name}: expected a C-contiguous 1-D or 2-D float64, int64 or bool "
                            f"array, found {type(a).__name__} {getattr(a, 'dtype', '')}")
        held.append(a)
    ptr = np.array([a.ctypes.data for a in held], dtype=np.int64)
    shape = np.array([(a.shape[0], a.shape[1] if a.ndim == 2 else 0) for a in held],
                     dtype=np.int64).reshape(len(held), 2)
    ival = np.array([int(given[n]) for n in ints], dtype=np.int64)
    fval = np.array([float(given[n]) for n in floats], dtype=np.float64)
    return Packed(ptr, shape, ival, fval, dict(zip(arrays, held, strict=True)))
