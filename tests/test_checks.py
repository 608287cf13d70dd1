"""laa_rl.checks: each check accepts its range and names value and range otherwise."""

import math
import re

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from laa_rl.checks import (
    check_choice,
    check_finite_positive,
    check_flag,
    check_integer,
    check_number,
    check_positive,
    check_probability,
    closest,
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


# --------------------------------------------------------------------------- flags
SPELLINGS = ["true", "True", "TRUE", "false", "False", "FALSE", "yes", "Yes", "YES", "no"]
SPELLINGS += ["No", "NO", "on", "On", "ON", "off", "Off", "OFF", "y", "n", "Y", "N", "yEs"]
SPELLINGS += ["tRUE", "nO", "maybe", "0", "1", "none", "null", ""]


@pytest.mark.parametrize("text", SPELLINGS)
def test_check_flag_reads_a_string_as_yaml_does(text):
    """The truth: what OmegaConf's YAML loader makes of ``key: <text>`` (a bool or not)."""
    read = OmegaConf.create(f"key: '{text}'" if text.strip() == "" else f"key: {text}").key
    if isinstance(read, bool):
        assert check_flag("age.known_control", text) is read
    else:
        with pytest.raises(ValueError, match=r"^age\.known_control=.* must be true or false"):
            check_flag("age.known_control", text)


@pytest.mark.parametrize("value", [True, False])
def test_check_flag_keeps_python_bools(value):
    assert check_flag("x", value) is value


@pytest.mark.parametrize("value", [0, 1, None, 0.0, np.int64(1), [True]])
def test_check_flag_refuses_what_is_no_boolean(value):
    with pytest.raises(ValueError, match=r"^x=.* must be true or false"):
        check_flag("x", value)


# --------------------------------------------------------------------------- numbers
@pytest.mark.parametrize(
    ("check", "message"),
    [
        (lambda v: check_finite_positive("dt", v), r"dt must be a number in \(0, inf\), got "),
        (lambda v: check_positive("dt", v), r"dt must be a number in \(0, inf\], got "),
    ],
)
@pytest.mark.parametrize("value", ["fast", "0.1", True, None, [0.1]])
def test_a_non_number_is_refused_with_the_range(check, message, value):
    """Before: ``could not convert string to float: 'fast'`` (no name, no range), and
    ``"0.1"`` or ``True`` were read as numbers."""
    with pytest.raises(ValueError, match=f"^{message}{re.escape(repr(value))}$"):
        check(value)


def test_numbers_of_every_kind_still_pass():
    for value in (0.1, 1, np.float32(0.5), np.int64(2), torch.tensor(0.25)):
        assert check_finite_positive("dt", value) == pytest.approx(float(value))


def test_check_integer_and_check_number_name_the_setting_and_range():
    assert check_integer("n", 8.0, 1) == 8
    with pytest.raises(ValueError, match=r"^estimator\.hidden_size=1\.5 must be an integer >= 1$"):
        check_integer("estimator.hidden_size", 1.5, 1)
    assert check_number("lr", 0.5, maximum=1.0) == 0.5
    with pytest.raises(
        ValueError, match=r"^lr_min=0\.1 must be a finite number >= 0 and <= 0\.01 "
    ):
        check_number("lr_min", 0.1, maximum=0.01, hint=" (hint)")
    with pytest.raises(ValueError, match=r"^m='big' must be a finite number > 0 \(or null\)$"):
        check_number("m", "big", strict=True, hint=" (or null)")


def test_closest_suggests_the_nearest_known_name_or_nothing():
    assert closest("trian.lr", ["train.lr", "eval.seed_offset"]) == "; did you mean 'train.lr'?"
    assert closest("bogus", ["train.lr", "eval.seed_offset"]) == ""
