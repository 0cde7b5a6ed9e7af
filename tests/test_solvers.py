"""One home for the solver names: the checker's errors, and every controller using it."""

from __future__ import annotations

import inspect

import pytest

from robq_sim.control import BACKENDS, CONTROLLERS, make_controller
from robq_sim.errors import InputError
from robq_sim.solvers import CVXPY_SOLVER_NAMES, SOLVERS, cvxpy_solver_name


def test_names_agree():
    assert tuple(CVXPY_SOLVER_NAMES) == SOLVERS


@pytest.mark.parametrize(("given", "expected"), [("clarabel", "CLARABEL"), ("SCS", "SCS"),
                                                 ("Clarabel", "CLARABEL")])
def test_cvxpy_name(given, expected):
    assert cvxpy_solver_name(given) == expected


@pytest.mark.parametrize("bad", ["mosek", "", None, 3, ["scs"]])
def test_unknown_solver_is_a_named_error(bad):
    with pytest.raises(InputError, match=r"^solver: expected one of \['clarabel', 'scs'\], found "
                       + repr(bad).replace("[", r"\[").replace("]", r"\]") + "$"):
        cvxpy_solver_name(bad)


@pytest.mark.parametrize("name", ["robust", "ofrmpc", "ofrmpc-qb"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_controllers_taking_a_solver_refuse_an_unknown_one(name, backend):
    with pytest.raises(InputError, match="solver: expected one of"):
        make_controller(name, backend, "mosek")


def test_factories_take_exactly_their_declared_options():
    for name, entry in CONTROLLERS.items():
        params = tuple(inspect.signature(entry.factory).parameters)
        assert params == entry.options, name
        assert set(entry.options) <= {"backend", "solver"}, name


def test_solver_reaches_the_controller():
    assert make_controller("robust", "cvxpy", "scs").solver == "scs"
    assert make_controller("robust", "fast", "scs").solver == "scs"
    assert make_controller("ofrmpc", solver="scs").backend == "cvxpy/scs"
    assert make_controller("ofrmpc-qb", solver="scs").quadratic_boundedness
