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
