"""laa_rl.checks: each check accepts its range and names value and range otherwise."""

import math

import pytest
import torch

from laa_rl.checks import (
    check_choice,
    check_finite_positive,
    check_positive,
    check_probability,
)


@pytest.mark.parametrize(
    ("value", "allow_zero", "expected"),
    [(0.5, False, 0.5), (3, False, 3.0), (math.inf, False, math.inf), (0.0, True, 0.0)],
)
def test_check_positive_accepts(value, allow_zero, expected):
    result = check_positive("x", value, allow_zero=allow_zero)
    assert result == expected and isinstance(result, float)


@pytest.mark.parametrize(
    ("value", "allow_zero", "message"),
    [
        (0.0, False, r"x must be in \(0, inf\], got 0\.0"),
        (-1.0, True, r"x must be in \[0, inf\], got -1\.0"),
        (math.nan, True, r"x must be in \[0, inf\], got nan"),
    ],
)
def test_check_positive_refuses(value, allow_zero, message):
    with pytest.raises(ValueError, match=message):
        check_positive("x", value, allow_zero=allow_zero)


def test_check_finite_positive():
    assert check_finite_positive("dt", 0.1) == 0.1
    assert check_finite_positive("f", 0.0, allow_zero=True) == 0.0
    with pytest.raises(ValueError, match=r"dt must be in \(0, inf\), got inf"):
        check_finite_positive("dt", math.inf)
    with pytest.raises(ValueError, match=r"f must be in \[0, inf\), got inf"):
        check_finite_positive("f", math.inf, allow_zero=True)
    with pytest.raises(ValueError, match=r"dt must be in \(0, inf\], got -0\.1"):
        check_finite_positive("dt", -0.1)


def test_check_choice():
    check_choice("stale", "ignore", ["ignore", "restart"])
    with pytest.raises(ValueError, match=r"stale='drop' is not one of \('ignore', 'restart'\)"):
        check_choice("stale", "drop", ["ignore", "restart"])
    with pytest.raises(ValueError, match=r"mode=None is not one of \('a',\)"):
        check_choice("mode", None, ("a",))


@pytest.mark.parametrize("value", [1e-12, 0.5, 1, 1.0, torch.tensor([0.1, 1.0])])
def test_check_probability_accepts_the_half_open_unit_interval(value):
    check_probability("p", value)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (0.0, r"p must lie in \(0, 1\], got 0\.0"),
        (1.5, r"p must lie in \(0, 1\], got 1\.5"),
        (math.nan, r"p must lie in \(0, 1\], got nan"),
        ("0.5", r"p must lie in \(0, 1\], got '0\.5'"),
        (True, r"p must be a number in \(0, 1\], got the bool True"),
        (torch.tensor([0.5, 0.0, 2.0]), r"p must lie in \(0, 1\], got 0\.0 \(in p=tensor"),
        (torch.tensor([True]), r"p must be a number in \(0, 1\], got the bool"),
    ],
)
def test_check_probability_refuses_and_names_the_first_bad_entry(value, message):
    with pytest.raises(ValueError, match=message):
        check_probability("p", value)
