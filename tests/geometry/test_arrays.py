import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.geometry.arrays import point_pairs


def test_point_pairs_validates_and_names_the_argument():
    a, b = point_pairs([[1, 2, 3]], np.zeros((1, 3), np.float32), "q_cam", "p_cad")
    assert a.dtype == b.dtype == np.float64 and a.flags.c_contiguous
    with pytest.raises(InputError, match="q_cam: expected shape Nx3"):
        point_pairs(np.zeros((4, 2)), np.zeros((4, 2)), "q_cam", "p_cad")
    with pytest.raises(InputError, match="p_cad: expected shape \\(4, 3\\) like q_cam"):
        point_pairs(np.zeros((4, 3)), np.zeros((5, 3)), "q_cam", "p_cad")
    with pytest.raises(InputError, match="NaN or inf"):
        point_pairs(np.full((2, 3), np.inf), np.zeros((2, 3)), "q_cam", "p_cad")
