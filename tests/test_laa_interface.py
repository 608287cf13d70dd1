"""The LAA takes the estimators' interface: any (nested) input/output keys, TorchRL's
recurrent mode routes a call to the whole-sequence path, a sequence needs a time dim."""

from __future__ import annotations

import doctest
import io

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import RandomPolicy
from torchrl.modules import set_recurrent_mode

from laa_rl.envs import make_env
from laa_rl.estimators import LAA
from laa_rl.estimators import laa as laa_module


@pytest.fixture(scope="module")
def rollout():
    env = make_env(
        {"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.3, "q": 0.5}, {}, num_envs=3, seed=0
    )
    torch.manual_seed(0)
    return env.rollout(40, RandomPolicy(env.action_spec), break_when_any_done=False)


@pytest.fixture(scope="module")
def laa(rollout):
    torch.manual_seed(1)
    model = LAA(6, 4, carry_lstm_state=True)
    model.fit_scaling(rollout)
    with torch.no_grad():  # a net far from the hold start, so the keys matter
        model.fc2.weight.normal_(0.0, 0.5)
    return model


def test_nested_keys_give_the_same_estimates(rollout, laa):
    moved = TensorDict(
        {
            ("net", "y"): rollout["received_measurement"],
            ("net", "first"): rollout["is_init"],
            ("net", "delta"): rollout["age"],
        },
        rollout.batch_size,
    )
    custom = laa.clone(
        measurement_key=("net", "y"),
        is_init_key=("net", "first"),
        age_key=("net", "delta"),
        out_key=("est", "y_hat"),
    )
    expected = laa.filter_sequence(rollout.clone())["estimate"]
    got = custom.filter_sequence(moved)[("est", "y_hat")]
    torch.testing.assert_close(got, expected)
    assert custom.prev_key == ("est", "y_hat_prev")
    step = custom(moved[:, 0].clone())  # one slot: the state goes to ("next", "est", ...)
    assert ("next", "est", "y_hat_h") in step.keys(include_nested=True)


def test_recurrent_mode_runs_the_whole_sequence(rollout, laa):
    expected = laa.filter_sequence(rollout.clone())["estimate"]
    with set_recurrent_mode(True):
        got = laa(rollout.clone())["estimate"]
    torch.testing.assert_close(got, expected)
    by_default = laa.clone(default_recurrent_mode=True)
    torch.testing.assert_close(by_default(rollout.clone())["estimate"], expected)
    # outside recurrent mode a call is one slot: [N] in, [N, 4] out
    assert laa(rollout[:, 0].clone())["estimate"].shape == (3, 4)


def test_a_sequence_without_a_time_dim_is_refused(rollout, laa):
    with pytest.raises(ValueError, match="needs a time dim"):
        laa.filter_sequence(rollout[:, 0].clone())


# ------------------------------------------------ inputs checked as the filters check them
@pytest.fixture(scope="module")
def cartpole_rollout():
    env = make_env({"name": "cartpole"}, {"mode": "fixed", "p": 0.3, "q": 0.5}, {}, seed=0)
    torch.manual_seed(0)
    return env.rollout(5, RandomPolicy(env.action_spec), break_when_any_done=False)


def saved_and_loaded(laa: LAA) -> LAA:
    """``laa`` through torch.save and a plain torch.load (weights_only=True) into a new LAA."""
    buffer = io.BytesIO()
    torch.save(laa.state_dict(), buffer)
    buffer.seek(0)
    loaded = LAA(**laa.init_kwargs)
    loaded.load_state_dict(torch.load(buffer))
    return loaded


@pytest.mark.parametrize("path", ["step", "sequence"])
def test_the_other_systems_rollout_is_refused_naming_the_size(cartpole_rollout, laa, path):
    """A cartpole rollout (y of 4 entries) fed to a linear-vehicle LAA (6), also one
    loaded from a saved state dict: the error names the key and both sizes."""
    assert cartpole_rollout["received_measurement"].shape[-1] == 4
    for model in (laa, saved_and_loaded(laa)):
        td = cartpole_rollout.clone() if path == "sequence" else cartpole_rollout[:, 0].clone()
        call = model.filter_sequence if path == "sequence" else model
        with pytest.raises(ValueError, match="received_measurement has last dim 4; .*=6"):
            call(td)


@pytest.mark.parametrize("path", ["step", "sequence"])
@pytest.mark.parametrize("key", ["received_measurement", "age", "is_init"])
def test_an_absent_input_is_a_key_error_naming_the_key(rollout, laa, key, path):
    td = rollout.exclude(key) if path == "sequence" else rollout[:, 0].exclude(key)
    call = laa.filter_sequence if path == "sequence" else laa
    with pytest.raises(KeyError, match=f"LAA reads '{key}', absent from the tensordict"):
        call(td)


@pytest.mark.parametrize("path", ["step", "sequence"])
def test_an_age_of_the_wrong_size_is_refused(rollout, laa, path):
    td = rollout.clone() if path == "sequence" else rollout[:, 0].clone()
    td["age"] = torch.cat([td["age"], td["age"][..., :1]], -1)  # three groups
    call = laa.filter_sequence if path == "sequence" else laa
    with pytest.raises(ValueError, match="age has last dim 3; expected 2"):
        call(td)


def test_docstring_examples_run():
    """The ``Examples:`` of the LAA's docstring (construction, online rollout, sequence)."""
    result = doctest.testmod(laa_module, optionflags=doctest.ELLIPSIS, raise_on_error=False)
    assert result.attempted > 0 and result.failed == 0


# ------------------------------------------------------------------ keys, inputs, dtype
def test_fit_scaling_reads_the_keys_it_is_given(rollout):
    """The same warm-up under other keys (y~ at the LAA's measurement_key, y at truth_key,
    the true age at true_age_key) fits the same scales and hold-error curve."""
    reference = LAA(6, 4)
    reference.fit_scaling(rollout)
    moved = TensorDict(
        {
            ("net", "y"): rollout["received_measurement"],
            ("sim", "y"): rollout["measurement"],
            ("net", "true_age"): rollout["age"],
        },
        rollout.batch_size,
    )
    custom = LAA(6, 4, measurement_key=("net", "y"))
    custom.fit_scaling(moved, truth_key=("sim", "y"), true_age_key=("net", "true_age"))
    for name in ("feature_scale", "delta_scale", "hold_error"):
        assert torch.equal(getattr(custom, name), getattr(reference, name)), name
    assert not torch.equal(custom.hold_error, torch.ones_like(custom.hold_error))
    with pytest.raises(KeyError, match="LAA reads 'measurement'"):
        custom.fit_scaling(moved)  # y under another key than the default


def test_an_laa_without_age_reads_no_age_and_no_received_flag(rollout, laa):
    """use_age=False: the age key is not an input (absent is fine); no LAA reads
    ``received`` (a fresh y~ shows in the age)."""
    no_age = LAA(6, 4, use_age=False)
    assert "age" not in no_age.in_keys and "received" not in laa.in_keys
    slim = rollout.exclude("age", "noisy_age", "received")
    full = no_age.filter_sequence(rollout.clone())["estimate"]
    torch.testing.assert_close(no_age.filter_sequence(slim.clone())["estimate"], full)
    stepped = no_age(slim[:, 0].clone())["estimate"]
    torch.testing.assert_close(stepped, full[:, 0])


def test_a_float64_laa_computes_reads_and_primes_in_float64(rollout, laa):
    """The base's dtype rule: the LAA computes in its weights' dtype (inputs cast to it,
    estimate and state written in it, the primer's specs too)."""
    wide = laa.clone().double()
    assert wide.compute_dtype == torch.float64
    got = wide.filter_sequence(rollout.clone())["estimate"]
    assert got.dtype == torch.float64
    expected = laa.filter_sequence(rollout.clone())["estimate"]
    torch.testing.assert_close(got.float(), expected, rtol=1e-4, atol=1e-4)
    slot = wide(rollout[:, 0].clone())
    assert slot["next", "estimate_h"].dtype == torch.float64
    primer = wide.make_tensordict_primer()
    assert all(spec.dtype == torch.float64 for spec in primer.primers.values())
