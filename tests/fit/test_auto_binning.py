"""``--binning auto``: unbinned while poses x pixels fit the budget, else the smallest even block within it."""

import pytest

from fit.binning import AUTO_RENDERED_VALUES, auto_binning


def test_small_captures_stay_unbinned():
    assert auto_binning((64, 96), poses=1) == 1  # the test captures
    assert auto_binning((240, 320), poses=1) == 1  # 76 800 values
    assert auto_binning((400, 400), poses=1) == 1  # exactly the budget: 160 000


@pytest.mark.parametrize("shape, poses, expected", [
    ((768, 1024), 12, 8),  # the default capture: 12 x 128 x 96 = 147 456 values
    ((768, 1024), 1, 4),  # one pose: 256 x 192 = 49 152 (2 x 2 gives 196 608, over the budget)
    ((401, 400), 1, 2),  # one value over the budget
])
def test_large_captures_get_the_smallest_even_block_within_the_budget(shape, poses, expected):
    b = auto_binning(shape, poses)
    assert b == expected
    ny, nx = shape
    assert poses * (ny // b) * (nx // b) <= AUTO_RENDERED_VALUES
    smaller = b - 2
    assert smaller < 2 or poses * (ny // smaller) * (nx // smaller) > AUTO_RENDERED_VALUES


def test_the_block_never_exceeds_the_frame():
    assert auto_binning((8, 8), poses=10**6, budget=1) == 8
