"""Public entries check shapes and name the argument: Controller.control (every law) and
run (a Scenario built in code, which skips the loader)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from robq_sim.control import make_controller
from robq_sim.control.base import ControlStep
from robq_sim.errors import ShapeError
from robq_sim.runner import run
from robq_sim.scenarios import load_scenario

A = np.array([[1.0, 0.01], [-11.725, 0.538]])
B = np.array([[0.0], [11.725]])
C = np.array([[1.0, 0.0]])
GOOD = ControlStep(k=1, xhat=np.array([2.0, 10.0]), P=100 * np.eye(2), W=np.diag([9.0, 25.0]), A=A, B=B,
                   Q=1e-3 * np.eye(2), R=np.eye(1), y=np.array([2.0]), C=C, V=np.array([[4e-4]]))
LAWS = [("robust", "fast"), ("robust", "cvxpy"), ("ce", "fast"), ("lqg", "fast"), ("ofrmpc", "fast")]


@pytest.mark.parametrize(("law", "backend"), LAWS)
def test_every_law_names_a_wrong_P(law, backend):
    ctrl = make_controller(law, backend)
    ctrl.reset()
    bad = dataclasses.replace(GOOD, P=np.eye(3))
    with pytest.raises(ShapeError, match=r"^P: expected \(2, 2\), found \(3, 3\)$"):
        ctrl.control(bad)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"xhat": np.ones(3)}, r"^xhat: expected \(2,\), found \(3,\)$"),
        ({"W": np.eye(1)}, r"^W: expected \(2, 2\), found \(1, 1\)$"),
        ({"W": None}, r"^W: expected a numpy array \(2, 2\), found NoneType$"),
        ({"R": np.eye(2)}, r"^R: expected \(1, 1\), found \(2, 2\)$"),
        ({"R": [[1.0]]}, r"^R: expected a numpy array \(1, 1\), found list$"),
        ({"y": np.ones(2)}, r"^y: expected \(1,\), found \(2,\)$"),
        ({"V": np.eye(2)}, r"^V: expected \(1, 1\), found \(2, 2\)$"),
        ({"u_prev": np.ones(2)}, r"^u_prev: expected \(1,\), found \(2,\)$"),
        ({"B": np.ones((3, 1))}, r"^B: expected \(2, 1\), found \(3, 1\)$"),
        ({"A": np.ones((2, 3))}, r"^A: expected a square matrix, found \(2, 3\)$"),
        ({"C": np.ones((1, 3))}, r"^C: expected \(1, 2\), found \(1, 3\)$"),
    ],
)
def test_every_field_is_named_after_good_steps(change, message):
    # the check caches the model after the first step: a later bad step is still caught
    ctrl = make_controller("robust", "fast")
    ctrl.reset()
    ctrl.control(GOOD)
    ctrl.control(dataclasses.replace(GOOD, k=2))
    with pytest.raises(ShapeError, match=message):
        ctrl.control(dataclasses.replace(GOOD, k=3, **change))


def test_run_names_a_wrong_shape_in_a_scenario_built_in_code():
    sc = load_scenario("paper-example2")
    ax = dataclasses.replace(sc.axes[0], P0=np.eye(3))
    with pytest.raises(ShapeError, match=r"scenario.axes\['x'\].P0: expected \(2, 2\), found \(3, 3\)"):
        run(dataclasses.replace(sc, axes=(ax,)), figures=False, progress=False)
