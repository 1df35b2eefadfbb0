"""handvis._check.check_array: shape patterns with wildcards, NaN, and errors that name the file and field."""
from __future__ import annotations

import numpy as np
import pytest

from handvis._check import check_array, format_shape, shape_matches
from handvis.errors import AnnotationError, CalibrationError, ShapeError


@pytest.mark.parametrize("shape, pattern, ok", [
    ((2, 3, 21, 2), ("...", "V", "J", 2), True),
    ((3, 21, 2), ("...", "V", "J", 2), True),          # no batch dims
    ((21, 2), ("...", "V", "J", 2), False),            # too few dims
    ((3, 21, 3), ("...", "V", "J", 2), False),         # wrong last dim
    ((4, 3, 4), (None, 3, 4), True),
    ((4, 3, 4), (-1, 3, 4), True),
    ((4, 3, 4), (4, 3, 3), False),
    ((5,), (5,), True),
    ((1, 5), (5,), False),
    ((), (), True),
])
def test_shape_patterns(shape, pattern, ok):
    assert shape_matches(shape, pattern) is ok


def test_format_shape_shows_names_and_wildcards():
    assert format_shape(("...", "V", None, 2)) == "(..., V, *, 2)"
    assert format_shape((3,)) == "(3,)"


def test_check_array_returns_float64_and_names_path_and_field(tmp_path):
    a = check_array([[1, 2], [3, 4]], (None, 2), field="xy")
    assert a.dtype == np.float64 and a.shape == (2, 2)
    src = tmp_path / "calib.toml"
    with pytest.raises(CalibrationError) as err:
        check_array(np.zeros((2, 3)), (3, 3), field="cam_0.matrix", path=src, error=CalibrationError,
                    where="camera 'a'")
    msg = str(err.value)
    assert "calib.toml" in msg and "field 'cam_0.matrix'" in msg and "camera 'a'" in msg and "(3, 3)" in msg
    assert err.value.path == str(src) and err.value.field == "cam_0.matrix"


def test_check_array_nan_is_refused_only_when_asked():
    x = [1.0, np.nan, 2.0]
    assert np.isnan(check_array(x, (3,), field="w")[1])
    with pytest.raises(ShapeError, match="field 'w'.*NaN or inf"):
        check_array(x, (3,), field="w", finite=True)
    with pytest.raises(AnnotationError, match="inf"):
        check_array([np.inf], (1,), field="v", error=AnnotationError, finite=True)


def test_check_array_non_numeric_and_reshape():
    for bad in ("1.5", {"a": 1}, [[1, 2], [3]], [object()]):
        with pytest.raises(ShapeError, match="field 'p'"):
            check_array(bad, None, field="p")
    # reshape only for exact patterns with the same number of elements
    assert check_array(np.ones((3, 1)), (3,), field="t", reshape=True).shape == (3,)
    with pytest.raises(ShapeError):
        check_array(np.ones((3, 1)), (3,), field="t")
    with pytest.raises(ShapeError):
        check_array(np.ones((3, 1)), (None,), field="t", reshape=True)


def test_copy_gives_an_independent_array():
    src = np.zeros(3)
    out = check_array(src, (3,), field="t", copy=True)
    out[0] = 1.0
    assert src[0] == 0.0
    assert check_array(src, (3,), field="t") is src  # no copy when not asked (float64 already)
