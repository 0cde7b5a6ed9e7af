"""The conic solvers robq-sim drives through CVXPY: one home for their names."""

from __future__ import annotations

from typing import Any

from robq_sim.errors import InputError

__all__ = ["CVXPY_SOLVER_NAMES", "SOLVERS", "cvxpy_solver_name"]

#: Solver names accepted by controllers, the CLI and campaign specs (lower case).
SOLVERS: tuple[str, ...] = ("clarabel", "scs")

#: Each solver name -> the name CVXPY's ``Problem.solve(solver=...)`` takes.
CVXPY_SOLVER_NAMES: dict[str, str] = {"clarabel": "CLARABEL", "scs": "SCS"}


def cvxpy_solver_name(solver: Any) -> str:
    """CVXPY's name for ``solver`` (case-insensitive, e.g. "clarabel" -> "CLARABEL").

    Raises InputError naming the argument, the accepted names and what was found."""
    key = solver.lower() if isinstance(solver, str) else solver
    if not isinstance(key, str) or key not in CVXPY_SOLVER_NAMES:
        raise InputError(f"solver: expected one of {sorted(CVXPY_SOLVER_NAMES)}, found {solver!r}")
    return CVXPY_SOLVER_NAMES[key]
