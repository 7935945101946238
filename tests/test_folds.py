import numpy as np
import pytest

from jaxpose.data import fold_indices, in_frame
from jaxpose.errors import JaxposeInputError


def test_speed_rule_for_12000():
    for f in range(1, 7):
        train, held = fold_indices(12000, f)
        expected = np.r_[(f - 1) * 1000 : f * 1000, 6000 + (f - 1) * 1000 : 6000 + f * 1000]
        np.testing.assert_array_equal(held, expected)
        assert len(train) == 10000 and not set(train) & set(held)


@pytest.mark.parametrize("n", [12, 37, 1200, 1001])
def test_folds_partition_any_n(n):
    held = [fold_indices(n, f)[1] for f in range(1, 7)]
    np.testing.assert_array_equal(np.sort(np.concatenate(held)), np.arange(n))
    sizes = [len(h) for h in held]
    assert max(sizes) - min(sizes) <= 2


@pytest.mark.parametrize("fold", [0, 7, -1])
def test_fold_out_of_range(fold):
    with pytest.raises(JaxposeInputError, match=f"fold {fold} is out of range 1..6"):
        fold_indices(1200, fold)


def test_in_frame_edges():
    uv = np.array([[[-0.5, 0.0], [-0.51, 0.0], [479.49, 299.49], [479.5, 10.0], [10.0, 10.0]]])
    np.testing.assert_array_equal(in_frame(uv, 480, 300), [[True, False, True, False, True]])
    z = np.array([[1.0, 1.0, 1.0, 1.0, -1.0]])
    np.testing.assert_array_equal(in_frame(uv, 480, 300, z), [[True, False, True, False, False]])
