import numpy as np
import pytest

from robq_sim.checks import as_matrix, as_psd, as_scalar, as_vector
from robq_sim.errors import NotFiniteError, NotPSDError, NotSymmetricError, ShapeError


def test_shape_error_names_argument_expected_and_found():
    with pytest.raises(ShapeError, match=r"W: expected \(2, 2\), found \(3, 3\)"):
        as_psd("W", np.eye(3), 2)


def test_vector_shape_error():
    with pytest.raises(ShapeError, match=r"xhat: expected \(2,\), found \(3,\)"):
        as_vector("xhat", [1, 2, 3], 2)


def test_nan_and_inf_are_named():
    with pytest.raises(NotFiniteError, match="P: expected finite values"):
        as_matrix("P", [[1.0, np.nan], [0.0, 1.0]])
    with pytest.raises(NotFiniteError, match="dt"):
        as_scalar("dt", np.inf)


def test_symmetry_tolerance_scales_with_matrix():
    big = 1e6 * np.eye(2)
    big[0, 1] += 1e-5  # 1e-11 relative: round-off, accepted
    assert np.allclose(as_psd("S", big), as_psd("S", big).T)
    with pytest.raises(NotSymmetricError, match="S: expected a symmetric matrix"):
        as_psd("S", [[1.0, 0.1], [0.0, 1.0]])


def test_psd_and_definite():
    as_psd("W", np.zeros((2, 2)))  # singular is allowed
    with pytest.raises(NotPSDError, match="W: expected a positive semidefinite"):
        as_psd("W", np.diag([1.0, -1e-3]))
    with pytest.raises(NotPSDError, match="R: expected a positive definite"):
        as_psd("R", np.zeros((1, 1)), definite=True)


def test_scalar_sign_checks():
    with pytest.raises(ShapeError, match="dt: expected a positive number, found -1"):
        as_scalar("dt", -1.0, positive=True)


def test_definite_is_decided_at_any_scale():
    # cond 1e12 but exactly definite (diagonal): accepted (an absolute eigenvalue guard
    # would refuse it as "not positive definite, smallest eigenvalue 1e-06")
    V = as_psd("V", np.diag([1e-6, 1e6]), definite=True)
    np.testing.assert_array_equal(V, np.diag([1e-6, 1e6]))
    as_psd("V", np.diag([1e-30, 1e30]), definite=True)
    # well scaled but singular to round-off: named as numerically singular
    with pytest.raises(NotPSDError, match="V: expected a positive definite matrix, found a numerically singular one"):
        as_psd("V", [[1.0, 1.0], [1.0, 1.0 + 1e-17]], definite=True)
    with pytest.raises(NotPSDError, match="numerically singular"):
        as_psd("V", 1e6 * np.array([[1.0, 1.0], [1.0, 1.0]]), definite=True)
    # clearly indefinite: named as not positive semidefinite
    with pytest.raises(NotPSDError, match=r"V: expected a positive definite matrix, found smallest eigenvalue -1 \(not positive semidefinite\)"):
        as_psd("V", np.diag([1.0, -1.0]), definite=True)
    # a rotated matrix of cond 1e12 is definite too (scaled smallest eigenvalue ~1e-12)
    Q = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    as_psd("V", (Q * [1.0, 1e-12]) @ Q.T, definite=True)


def test_expect_shape_names_the_argument():
    from robq_sim.checks import expect_shape

    expect_shape("C", np.zeros((1, 2)), (1, 2))
    expect_shape("B", np.zeros((2, 3)), (2, None))
    with pytest.raises(ShapeError, match=r"C: expected \(1, 2\), found \(2, 2\)"):
        expect_shape("C", np.zeros((2, 2)), (1, 2))
    with pytest.raises(ShapeError, match=r"u: expected \(1,\), found \(1, 1\)"):
        expect_shape("u", np.zeros((1, 1)), (1,))
