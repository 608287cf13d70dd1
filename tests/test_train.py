"""Algorithm 1 training: beats hold on held-out episodes, resumes exactly, fails clearly."""

from __future__ import annotations

import hashlib
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

import laa_rl.train as train_mod
from laa_rl.evaluate import evaluate_config
from laa_rl.factories import make_laa, scheduled_lr
from laa_rl.losses import make_loss_fn
from laa_rl.settings import TrainSettings
from laa_rl.storage.checkpoint import load_model
from laa_rl.train import NonFiniteLossError, train

CONF = str(Path(__file__).resolve().parents[1] / "conf")
TINY = ["train=tiny", "eval=tiny", "logger.backend=none", "train.progress=false"]


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, *overrides])


def test_short_seeded_training_beats_hold_on_held_out_episodes(tmp_path):
    cfg = cfg_of(
        "train.num_envs=16",
        "train.episodes=32",
        "train.episode_len=200",
        "train.updates_per_step=2",
        "eval.num_episodes=32",
        "eval.episode_len=300",
        "eval.baselines=[hold]",
    )
    result = train(cfg, tmp_path)
    assert result.counters.updates > 500
    metrics = evaluate_config(cfg, result.model.eval())
    est = metrics["settings"][0]["estimators"]
    laa, hold = est["laa"]["rmse_total"], est["hold"]["rmse_total"]
    assert laa < 0.8 * hold, (laa, hold)
    # the paper's total is the root of the summed component MSEs
    comps = est["laa"]["rmse_components"].values()
    assert laa == pytest.approx(sum(c * c for c in comps) ** 0.5, rel=1e-9)


def test_sequence_replay_trains_beats_hold_and_lowers_the_loss(tmp_path):
    cfg = cfg_of(
        "train=sequence",
        "train.progress=false",
        "train.num_envs=16",
        "train.episodes=32",
        "train.episode_len=200",
        "train.chunk_len=50",
        "train.seq_len=16",
        "train.burn_in=4",
        "train.updates_per_step=1",
        "train.buffer_size=10000",
        "train.scaling_warmup=50",
        "++train.loss_weighting=none",
        "eval.num_episodes=32",
        "eval.episode_len=300",
        "eval.baselines=[hold]",
    )
    result = train(cfg, tmp_path)
    assert result.counters.updates == 2 * 200 * 1
    # measured (seeds 0, 1): the mean chunk loss falls from 6.4 / 4.0 (first two chunks) to
    # 2.5 / 1.7 (last two); LAA / hold on held-out episodes 0.66 / 0.70
    losses = result.losses
    assert np.mean(losses[-2:]) < 0.6 * np.mean(losses[:2]), losses
    est = evaluate_config(cfg, result.model.eval())["settings"][0]["estimators"]
    assert est["laa"]["rmse_total"] < 0.8 * est["hold"]["rmse_total"]


class _Killed(RuntimeError):
    pass


def _state(result):
    model = {k: v.clone() for k, v in result.model.state_dict().items()}
    return model, vars(result.counters)


@pytest.mark.parametrize("replay", ["transition", "sequence"])
def test_resume_after_a_kill_equals_the_uninterrupted_run(tmp_path, monkeypatch, replay):
    overrides = [
        "train.episodes=24",
        "train.episode_len=60",
        "train.chunk_len=20",
        "train.seq_len=10",
        "train.burn_in=2",
        f"train.replay={replay}",
    ]
    cfg = cfg_of(*overrides)
    straight = _state(train(cfg, tmp_path / "straight"))

    # kill in the middle of round 3 (after the round-2 checkpoint), then rerun the same job
    calls = {"n": 0}
    real_step_mdp = train_mod.step_mdp

    def dying_step_mdp(td):
        calls["n"] += 1
        if calls["n"] == 2 * 3 + 2:  # 3 chunks per round: round 3, second chunk
            raise _Killed("simulated kill")
        return real_step_mdp(td)

    monkeypatch.setattr(train_mod, "step_mdp", dying_step_mdp)
    with pytest.raises(_Killed):
        train(cfg, tmp_path / "killed")
    monkeypatch.setattr(train_mod, "step_mdp", real_step_mdp)
    saved = torch.load(tmp_path / "killed" / "checkpoint.pt", weights_only=False)
    assert saved["counters"]["round"] == 2
    resumed = train(cfg, tmp_path / "killed")
    assert resumed.resumed
    model, counters = _state(resumed)
    assert counters == straight[1]
    for name, value in straight[0].items():
        assert torch.equal(model[name], value), name


def test_same_seed_same_result_and_other_seed_differs(tmp_path):
    a = train(cfg_of(), tmp_path / "a").model.state_dict()
    b = train(cfg_of(), tmp_path / "b").model.state_dict()
    c = train(cfg_of("seed=1"), tmp_path / "c").model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["net.fc2.weight"], c["net.fc2.weight"])


def test_transition_loss_in_both_units_equals_the_hand_formula():
    """An LAA whose FC2 has zero weights and bias b outputs y~[:4] + delta_scale * b whatever
    its input; the loss is then written out by hand (loss_weighting none)."""
    cfg = cfg_of()
    laa = make_laa(cfg, 6, 4)
    laa.delta_scale.copy_(torch.tensor([2.0, 2.0, 0.5, 0.5]))
    with torch.no_grad():
        laa.fc2.weight.zero_()
        laa.fc2.bias.copy_(torch.tensor([0.5, -1.0, 2.0, 0.0]))  # delta_scale * b = [1, -2, 1, 0]
    gen = torch.Generator().manual_seed(0)
    y_tilde = torch.randn(2, 6, generator=gen)  # the controls and prev must not matter
    y_tilde[:, :4] = torch.tensor([[0.0, 0, 0, 0], [1, 1, 1, 1]])
    batch = TensorDict(
        {
            "prev": torch.randn(2, 4, generator=gen),
            "y_tilde": y_tilde,
            "target": torch.tensor([[1.0, 0, 1, 1], [0, 0, 0, 0]]),
            "age": torch.rand(2, 2, generator=gen) * 10,
            "loss_age": torch.tensor([[3.0], [0.0]]),
            "h": torch.randn(2, 64, generator=gen),
            "c": torch.randn(2, 64, generator=gen),
            "is_init": torch.zeros(2, 1, dtype=torch.bool),
        },
        [2],
    )
    # errors est - target: [0, -2, 0, -1] (sum of squares 5) and [2, -1, 2, 1] (10): mean 7.5
    settings = replace(TrainSettings.from_config(cfg.train), loss_weighting="none")
    measured = make_loss_fn(laa, replace(settings, loss_units="measurement"))(batch)
    scaled = make_loss_fn(laa, replace(settings, loss_units="increment"))(batch)
    torch.testing.assert_close(measured, torch.tensor(7.5))
    # increment units: divided by mean(delta_scale^2) = (4 + 4 + 0.25 + 0.25) / 4 = 2.125
    torch.testing.assert_close(scaled, torch.tensor(7.5 / 2.125))


def test_gradient_clipping_bounds_every_step(tmp_path, monkeypatch):
    """With ``max_grad_norm`` every optimizer step sees a global gradient norm within it."""
    norms = []
    step = torch.optim.Adam.step

    def recording_step(self, *args, **kwargs):
        grads = [p.grad for group in self.param_groups for p in group["params"]]
        norms.append(float(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads]))))
        return step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", recording_step)
    train(cfg_of(), tmp_path / "free")
    free, norms[:] = list(norms), []
    limit = 0.5 * float(np.median(free))  # binding on about half of the steps
    train(cfg_of(f"train.max_grad_norm={limit}"), tmp_path / "clipped")
    assert len(norms) == len(free) > 10
    assert max(norms) <= limit * (1 + 1e-5) < max(free)


def test_cosine_schedule_against_the_closed_form():
    base = TrainSettings.from_config(cfg_of().train)
    settings = replace(base, lr=1e-3, lr_min=1e-4, lr_schedule="cosine")
    # lr_min + (lr - lr_min) (1 + cos(pi k / K)) / 2 with K = 8, by hand
    expected = {0: 1e-3, 2: 1e-4 + 9e-4 * (1 + math.sqrt(0.5)) / 2, 4: 5.5e-4, 8: 1e-4, 20: 1e-4}
    for update, lr in expected.items():
        assert scheduled_lr(settings, update, 8) == pytest.approx(lr, rel=1e-12)
    # a plan of one step (or none) still starts at lr and ends at lr_min
    assert scheduled_lr(settings, 0, 1) == pytest.approx(1e-3, rel=1e-12)
    assert scheduled_lr(settings, 1, 1) == pytest.approx(1e-4, rel=1e-12)
    assert scheduled_lr(settings, 1, 0) == pytest.approx(1e-4, rel=1e-12)
    constant = replace(base, lr=3e-4, lr_min=0.0, lr_schedule="constant")
    assert {scheduled_lr(constant, k, 8) for k in (0, 5, 99)} == {3e-4}
    with pytest.raises(ValueError, match="lr_schedule='linear'"):
        replace(base, lr_schedule="linear")


def test_every_gradient_step_uses_the_scheduled_learning_rate(tmp_path, monkeypatch):
    used = []
    step = torch.optim.Adam.step

    def recording_step(self, *args, **kwargs):
        used.append(self.param_groups[0]["lr"])
        return step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", recording_step)
    cfg = cfg_of("train.lr_schedule=cosine", "train.lr=2e-3", "train.lr_min=2e-4")
    train(cfg, tmp_path)
    # 2 rounds x 100 slots x 1 update planned; the first chunk (8 x 25 = 200 < 256
    # experiences, learning_starts) takes none of its 25, so the 175 steps run k = 0 .. 174
    total = 2 * 100
    assert len(used) == 175
    for k, lr in enumerate(used):
        assert lr == pytest.approx(2e-4 + 1.8e-3 * (1 + math.cos(math.pi * k / total)) / 2)


def test_init_from_starts_from_the_checkpoint_weights_and_scales(tmp_path):
    first = train(cfg_of(), tmp_path / "first")
    trained = first.model.state_dict()
    # no gradient step: the run ends with exactly the weights and scales it was given
    frozen = cfg_of(f"train.init_from={first.checkpoint}", "train.updates_per_step=0")
    loaded = train(frozen, tmp_path / "loaded").model.state_dict()
    assert set(loaded) == set(trained)
    for name, value in trained.items():
        assert torch.equal(loaded[name], value), name
    # without init_from the same run keeps its fresh initialisation, not the trained weights
    fresh = train(cfg_of("train.updates_per_step=0"), tmp_path / "fresh").model.state_dict()
    assert not torch.equal(fresh["net.fc2.weight"], trained["net.fc2.weight"])


@pytest.fixture(scope="module")
def linear_checkpoint(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("ckpt")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name="config", overrides=TINY)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    train(cfg, run)
    torch.set_num_threads(threads)
    return run / "checkpoint.pt"


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["system=cartpole"], "system: checkpoint 'linear_vehicle' vs this run 'cartpole'"),
        (["estimator.use_age=false"], "input_size: checkpoint 12 vs this run 10"),
    ],
)
def test_checkpoint_of_another_system_or_input_size_is_refused(linear_checkpoint, overrides, match):
    cfg = cfg_of(*overrides)
    dims = (4, 3) if "system=cartpole" in overrides else (6, 4)
    with pytest.raises(ValueError, match=match):
        load_model(linear_checkpoint, cfg, make_laa(cfg, *dims))


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        train(cfg_of("train.resume=true"), tmp_path)
    missing = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError, match="checkpoint not found: .*nope.pt"):
        train(cfg_of(f"train.init_from={missing}"), tmp_path / "other")


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(linear_checkpoint, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    ckpt = run / "checkpoint.pt"
    ckpt.write_bytes(linear_checkpoint.read_bytes())
    digest = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    # continue the finished run for more rounds with an absurd step size: Adam moves every
    # weight by ~1e30, the estimate overflows and the loss is inf
    cfg = cfg_of("train.lr=1e30", "train.episodes=32")
    with pytest.raises(NonFiniteLossError, match="non-finite loss .* Last good checkpoint kept"):
        train(cfg, run)
    assert hashlib.sha256(ckpt.read_bytes()).hexdigest() == digest


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("train.replay=lstm", "train.replay='lstm'"),
        ("train.replay_state=random", "train.replay_state='random'"),
        ("train.num_envs=0", "train.num_envs=0"),
        ("train.resume=maybe", "train.resume='maybe'"),
        ("train.max_grad_norm=0", "train.max_grad_norm=0"),
        ("train.loss_units=radians", "train.loss_units='radians'"),
    ],
)
def test_bad_train_options_raise_value_error(tmp_path, override, match):
    with pytest.raises(ValueError, match=match):
        train(cfg_of(override), tmp_path)
