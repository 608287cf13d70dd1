"""The hold error by age, the age-balanced loss and the scale warm-up (hand-computed truths)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict

from laa_rl.episodes import episode_plan, scaling_rollout
from laa_rl.estimators.laa import AGE_GRID_SIZE, AGE_GRID_STEP, LAA, fit_hold_error
from laa_rl.factories import make_laa
from laa_rl.losses import make_loss_fn, make_loss_reduction
from laa_rl.settings import TrainSettings

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=["logger.backend=none", *overrides])


def grid_age(k: int) -> float:
    return math.expm1(k * AGE_GRID_STEP)


def test_fit_hold_error_recovers_a_known_error_curve():
    # delta ~ N(0, (2 * age)^2) at ages that sit exactly on grid points 1..8: the fit is the
    # RMS there (2 * age, within sampling error), flat past the data, age 0 = point 1
    gen = torch.Generator().manual_seed(0)
    points = torch.arange(1, 9)
    ages = torch.tensor([grid_age(int(k)) for k in points]).repeat_interleave(4000)
    delta = torch.randn(len(ages), 2, generator=gen) * (2.0 * ages).unsqueeze(-1)
    fitted = fit_hold_error(delta, ages)
    assert fitted.shape == (AGE_GRID_SIZE, 2)
    expected = 2.0 * torch.tensor([grid_age(int(k)) for k in points])
    # RMS of 4000 normal draws: relative standard error 1 / sqrt(2 * 4000) = 1.1%; 5 SE
    torch.testing.assert_close(fitted[1:9, 0], expected, rtol=0.056, atol=0)
    assert torch.equal(fitted[0], fitted[1])
    assert torch.equal(fitted[9:], fitted[8].expand(AGE_GRID_SIZE - 9, 2))
    assert bool((fitted[1:] >= fitted[:-1]).all())


def test_fit_hold_error_interpolates_sparse_points_log_linearly():
    # points 2 and 6 populated (RMS 1 and e^4); point 4 empty: exp of the midpoint = e^2
    n = 400
    ages = torch.tensor([grid_age(2)] * n + [grid_age(6)] * n)
    sign = torch.tensor([1.0, -1.0]).repeat(n)  # |delta| constant: the RMS is exact
    delta = (torch.cat([torch.ones(n), torch.full((n,), math.exp(4.0))]) * sign).unsqueeze(-1)
    fitted = fit_hold_error(delta, ages)[:, 0]
    torch.testing.assert_close(fitted[4], torch.tensor(math.exp(2.0)))
    torch.testing.assert_close(fitted[3], torch.tensor(math.exp(1.0)))
    assert fitted[0] == fitted[1] == pytest.approx(1.0)  # flat below the first point


def test_hold_error_at_is_log_linear_between_grid_points():
    laa = LAA(6, 4, feature_scale=[1.0] * 6, delta_scale=[1.0] * 4)
    k = torch.arange(AGE_GRID_SIZE, dtype=torch.float32)
    laa.hold_error.copy_(torch.exp(0.3 * k).unsqueeze(-1).expand(-1, 4))
    for position in (0.0, 1.0, 2.5, 7.25):
        age = torch.tensor([[math.expm1(position * AGE_GRID_STEP), 0.0]])
        expected = math.exp(0.3 * position)
        torch.testing.assert_close(laa.hold_error_at(age), torch.full((1, 4), expected))
    far = torch.tensor([[1e12, 0.0]])  # past the grid: the last point
    torch.testing.assert_close(laa.hold_error_at(far), laa.hold_error[-1:].clone())


def _batch(gen, n=16):
    return TensorDict(
        {
            "prev": torch.randn(n, 4, generator=gen),
            "y_tilde": torch.randn(n, 6, generator=gen),
            "target": torch.randn(n, 4, generator=gen),
            "age": torch.rand(n, 2, generator=gen) * 50,
            "loss_age": torch.rand(n, 1, generator=gen) * 50,
        },
        [n],
    )


def _estimate(laa, batch):
    zeros = batch["prev"].new_zeros(len(batch), laa.hidden_size)
    return laa.step(batch["prev"], batch["y_tilde"], batch["age"], zeros, zeros)[0]


def test_hold_weighting_divides_each_component_by_the_hold_mse_at_its_age():
    cfg = cfg_of("train.loss_weighting=hold")
    laa = make_laa(cfg, 6, 4)
    laa.delta_scale.copy_(torch.tensor([2.0, 2.0, 0.5, 0.5]))
    k = torch.arange(AGE_GRID_SIZE, dtype=torch.float32).unsqueeze(-1)
    laa.hold_error.copy_(torch.exp(0.2 * k) * torch.tensor([3.0, 3.0, 1.0, 1.0]))
    batch = _batch(torch.Generator().manual_seed(1))
    loss = make_loss_fn(laa, cfg.train)(batch)
    est = _estimate(laa, batch)
    position = torch.log1p(batch["loss_age"][:, 0]) / AGE_GRID_STEP  # by hand: exp(0.2 pos)
    sigma = torch.exp(0.2 * position).unsqueeze(-1) * torch.tensor([3.0, 3.0, 1.0, 1.0])
    expected = ((est - batch["target"]) / sigma).pow(2).sum(-1).mean()
    torch.testing.assert_close(loss, expected)


def _hold_setup(power):
    overrides = ["train.loss_weighting=hold", f"train.loss_hold_power={power}"]
    cfg = cfg_of(*overrides)
    laa = make_laa(cfg, 6, 4)
    laa.delta_scale.copy_(torch.tensor([2.0, 2.0, 0.5, 0.5]))  # mean square 2.125
    k = torch.arange(AGE_GRID_SIZE, dtype=torch.float32).unsqueeze(-1)
    laa.hold_error.copy_(torch.exp(0.2 * k) * torch.tensor([3.0, 3.0, 1.0, 1.0]))
    return cfg, laa


def test_a_tempered_hold_weighting_interpolates_the_full_balance_and_the_plain_mean():
    batch = _batch(torch.Generator().manual_seed(4))
    position = torch.log1p(batch["loss_age"][:, 0]) / AGE_GRID_STEP
    sigma = torch.exp(0.2 * position).unsqueeze(-1) * torch.tensor([3.0, 3.0, 1.0, 1.0])
    for power in (0.5, 0.25):
        cfg, laa = _hold_setup(power)
        sq = (_estimate(laa, batch) - batch["target"]).pow(2)
        # by hand: sigma^(2 alpha) per component, the increment unit 2.125^(1 - alpha)
        expected = (sq / (sigma ** (2 * power) * 2.125 ** (1 - power))).sum(-1).mean()
        torch.testing.assert_close(make_loss_fn(laa, cfg.train)(batch), expected)
    cfg, laa = _hold_setup(1.0)  # alpha = 1: the full balance, as null
    full = make_loss_fn(laa, cfg.train)(batch)
    torch.testing.assert_close(
        full, make_loss_fn(laa, {**cfg.train, "loss_hold_power": None})(batch)
    )
    sq = (_estimate(laa, batch) - batch["target"]).pow(2)
    torch.testing.assert_close(full, (sq / sigma.pow(2)).sum(-1).mean())


def test_age_power_weighting_is_a_weighted_mean():
    cfg = cfg_of("train.loss_weighting=age_power", "train.loss_units=measurement")
    cfg.train.loss_age_scale, cfg.train.loss_age_power = 5.0, 2.0
    laa = make_laa(cfg, 6, 4)
    laa.delta_scale.fill_(1.0)
    batch = _batch(torch.Generator().manual_seed(2))
    loss = make_loss_fn(laa, cfg.train)(batch)
    sq = (_estimate(laa, batch) - batch["target"]).pow(2).sum(-1)
    weight = 1.0 / (1.0 + batch["loss_age"][:, 0] / 5.0) ** 2
    torch.testing.assert_close(loss, (weight * sq).sum() / weight.sum())


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"loss_weighting": "inverse"}, "train.loss_weighting='inverse' is not one of"),
        ({"loss_weighting": "age_power", "loss_age_scale": float("inf")}, "loss_age_scale"),
        ({"loss_weighting": "age_power", "loss_age_scale": 0.0}, "loss_age_scale"),
        ({"loss_weighting": "age_power", "loss_age_power": -1.0}, "loss_age_power"),
        ({"loss_weighting": "age_power", "loss_age_power": float("nan")}, "loss_age_power"),
        (
            {"loss_weighting": "hold", "loss_hold_power": 0.0},
            r"loss_hold_power=0.0 must be in \(0, 1\]",
        ),
        ({"loss_weighting": "hold", "loss_hold_power": 1.5}, "train.loss_hold_power=1.5 must be"),
        ({"loss_weighting": "hold", "loss_hold_power": True}, "loss_hold_power=True must be"),
        ({"loss_weighting": "hold", "loss_hold_power": float("nan")}, "loss_hold_power=nan"),
    ],
)
def test_bad_loss_weightings_are_refused(override, message):
    cfg = cfg_of()
    laa = make_laa(cfg, 6, 4)
    with pytest.raises(ValueError, match=message):
        make_loss_reduction(laa, {**cfg.train, **override})


def test_weighted_loss_needs_the_age_and_says_so():
    cfg = cfg_of("train.loss_weighting=hold")
    laa = make_laa(cfg, 6, 4)
    batch = _batch(torch.Generator().manual_seed(3)).exclude("loss_age")
    with pytest.raises(KeyError, match="loss_age"):
        make_loss_fn(laa, cfg.train)(batch)


def test_age_scaled_increment_decodes_with_the_hold_error_at_the_age():
    laa = LAA(6, 4, feature_scale=[1.0] * 6, delta_scale=[1.0] * 4, increment_scale="age")
    laa.hold_error.copy_(torch.linspace(1.0, 40.0, AGE_GRID_SIZE).unsqueeze(-1).expand(-1, 4))
    out = torch.tensor([[0.5, -1.0, 2.0, 0.0]])
    y_tilde = torch.arange(6.0).unsqueeze(0)
    age = torch.tensor([[grid_age(3), 0.0]])
    decoded = laa.decode(out, y_tilde, age)
    torch.testing.assert_close(decoded, y_tilde[:, :4] + laa.hold_error[3] * out)
    with pytest.raises(ValueError, match="increment_scale='age' needs use_age=True"):
        LAA(6, 4, use_age=False, increment_scale="age")
    with pytest.raises(ValueError, match="increment_scale='sqrt'"):
        LAA(6, 4, increment_scale="sqrt")


@pytest.mark.parametrize(("network", "max_spread"), [("fixed", 1.10), ("varying", 1.35)])
def test_scales_do_not_depend_on_the_preset_and_little_on_the_seed(network, max_spread):
    # The paper preset (one env) and the quick preset (128 envs) fit on the same warm-up
    # (train.scaling_envs x train.scaling_warmup), so they fit the same scales. Across 5 seeds
    # the hold-error curve at the well-sampled ages (grid points 1-7, up to ~32 slots) lies
    # within 10%; so does delta_scale (the std of y - y~) on a fixed network. On the varying
    # network that std is carried by a few long outages (heavy tail): measured spread 1.20
    # over 5 seeds with 256 x 1000 slots and 1.15 with 1024 x 1000 (it was 21x, 2.0-42.6 m,
    # with the old one-env warm-up).
    deltas, curves = [], []
    for seed in range(5):
        for preset in ("paper", "quick") if seed == 0 else ("paper",):
            cfg = cfg_of(f"train={preset}", f"network={network}", f"seed={seed}")
            laa = make_laa(cfg, 6, 4)
            laa.fit_scaling(scaling_rollout(cfg))
            deltas.append(laa.delta_scale.clone())
            curves.append(laa.hold_error[1:8].clone())
    assert torch.equal(deltas[0], deltas[1]) and torch.equal(curves[0], curves[1])
    deltas, curves = torch.stack(deltas), torch.stack(curves)
    delta_spread = deltas.max(0).values / deltas.min(0).values
    curve_spread = curves.max(0).values / curves.min(0).values
    assert bool((delta_spread <= max_spread).all()), delta_spread
    assert bool((curve_spread <= 1.10).all()), curve_spread


@pytest.mark.parametrize(
    ("p", "q", "plan"),
    [
        (0.1, 0.3, (1000, 4)),  # mean age 11.7 slots: 8x fits in 1000
        (0.297, 0.3, (2000, 2)),  # 233.4 -> 1868 slots needed: 2 rounds of 2000
        (0.499, 0.5, (4000, 1)),  # 500 -> 4000 needed: one round of all 4000
        (0.0069, 0.007, (4000, 1)),  # 9934 -> capped by the planned 4 x 1000 batched slots
    ],
)
def test_episodes_grow_with_the_mean_age_at_constant_frames(p, q, plan):
    tcfg = _quick_plan()
    network = {"mode": "fixed", "p": p, "q": q}
    assert episode_plan(tcfg, network) == plan
    assert episode_plan(replace(tcfg, episode_len_mean_ages=None), network) == (1000, 4)
    assert episode_plan(tcfg, {"mode": "varying"}) == (1000, 4)


def _quick_plan() -> TrainSettings:
    """The quick preset's plan: 512 episodes of 1000 slots, 128 at a time, 8 mean ages."""
    settings = TrainSettings.from_config(cfg_of().train)
    assert (settings.episode_len, settings.episodes, settings.num_envs) == (1000, 512, 128)
    return replace(settings, episode_len_mean_ages=8, episode_len_min=None)


@pytest.mark.parametrize(
    ("network", "min_len", "plan"),
    [
        ({"mode": "varying"}, 4000, (4000, 1)),  # the minimum holds on a varying network too
        ({"mode": "fixed", "p": 0.1, "q": 0.3}, 4000, (4000, 1)),  # 8 x 11.7 slots < 4000
        ({"mode": "fixed", "p": 0.1, "q": 0.3}, 2000, (2000, 2)),
        ({"mode": "fixed", "p": 0.1, "q": 0.3}, 1000, (1000, 4)),  # met as configured
        ({"mode": "fixed", "p": 0.499, "q": 0.5}, 2000, (4000, 1)),  # the mean age needs more
        ({"mode": "fixed", "p": 0.1, "q": 0.3}, None, (1000, 4)),
    ],
)
def test_a_minimum_episode_length_lengthens_episodes_at_constant_frames(network, min_len, plan):
    assert episode_plan(replace(_quick_plan(), episode_len_min=min_len), network) == plan


@pytest.mark.parametrize(
    ("overrides", "min_len", "plan"),
    [
        (["system=cartpole"], 4000, (4000, 1)),  # the cartpole's own minimum
        (["system=cartpole", "network=varying"], 4000, (4000, 1)),
        (["system=cartpole", "train.episode_len_min=null"], None, (1000, 4)),
        (["system=cartpole", "train=tiny"], None, (100, 2)),  # smoke budget: as configured
        ([], None, (1000, 4)),  # the linear vehicle has none
        (["train.episode_len_min=2000"], 2000, (2000, 2)),
    ],
)
def test_the_cartpole_trains_on_episodes_as_long_as_the_reference_test(overrides, min_len, plan):
    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    tcfg = OmegaConf.to_container(cfg.train, resolve=True)
    assert tcfg["episode_len_min"] == min_len
    assert episode_plan(tcfg, OmegaConf.to_container(cfg.network, resolve=True)) == plan
