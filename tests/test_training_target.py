"""What Algorithm 1 learns from: the experience {I(t), y(t)} of a rollout lines up slot by
slot (target y(t), not y(t+1); y^(t-1) the online estimate; the stored (h, c) the state the
online net entered slot t with), replaying it reproduces the online estimates exactly, and
an LAA trained on a noise-free vehicle estimates y(t), not y(t+1)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import RandomPolicy

from laa_rl import keys
from laa_rl.factories import make_laa, make_run_env
from laa_rl.losses import make_loss_fn
from laa_rl.train import experiences, train

CONF = str(Path(__file__).resolve().parents[1] / "conf")
TINY = ["train=tiny", "eval=tiny", "logger.backend=none", "train.progress=false"]
# the loss as Algorithm 1 writes it: units of y, every sample weighted alike
PAPER_LOSS = {"loss_units": "measurement", "loss_weighting": "none"}


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, *overrides])


def online_rollout(replay_state: str, slots: int = 40, num_envs: int = 6):
    """An LAA with order-one output weights run online on the vehicle, as the training loop
    runs it (LAA then RandomPolicy), with a restart of env 0 in the middle."""
    cfg = cfg_of(f"train.replay_state={replay_state}", "network.p=0.2", "network.q=0.3")
    laa = make_laa(cfg, 6, 4)
    laa.delta_scale.copy_(torch.tensor([1.0, 1.0, 0.5, 0.5]))
    laa.feature_scale.copy_(torch.tensor([500.0, 500.0, 5.0, 5.0, 2.0, 2.0]))
    laa.scale_given.fill_(True)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        laa.fc2.weight.copy_(torch.randn(laa.fc2.weight.shape, generator=gen))
    env = make_run_env(cfg, num_envs=num_envs, seed=3)
    env.append_transform(laa.make_tensordict_primer())
    torch.manual_seed(3)
    with torch.no_grad():
        rollout = env.rollout(slots, TensorDictSequential(laa, RandomPolicy(env.action_spec)))
    return cfg, laa, rollout


@pytest.mark.parametrize("replay_state", ["stored", "zero"])
def test_experiences_line_up_with_their_slot(replay_state):
    cfg, laa, rollout = online_rollout(replay_state)
    n, t = rollout.batch_size
    exp = experiences(laa, rollout, first_segment=5).reshape(n, t)
    # target: y(t) of the same slot, the state part
    measurement = rollout[keys.MEASUREMENT]
    assert torch.equal(exp["target"], measurement[..., :4])
    assert not torch.equal(exp["target"][:, :-1], measurement[:, 1:, :4])
    assert torch.equal(exp["y_tilde"], rollout[keys.RECEIVED_MEASUREMENT])
    assert torch.equal(exp["age"], rollout[keys.AGE])
    loss_age = exp.get("loss_age", None)  # what an age-weighted loss weighs by
    if loss_age is not None:  # the true state-group age, whatever age the LAA reads
        assert torch.equal(loss_age, rollout[keys.AGE][..., :1])
    # y^(t-1): the online estimate of the previous slot; y~(0)[:4] on the first slot
    assert torch.equal(exp["prev"][:, 1:], rollout["estimate"][:, :-1])
    assert torch.equal(exp["prev"][:, 0], rollout[keys.RECEIVED_MEASUREMENT][:, 0, :4])
    assert torch.equal(exp["traj"][:, 0], torch.arange(5, 5 + n))
    if replay_state == "stored":
        # (h, c): zero on the first slot, then what the online cell wrote at t - 1
        assert not exp["h"][:, 0].any() and not exp["c"][:, 0].any()
        assert torch.equal(exp["h"][:, 1:], rollout["next", "estimate_h"][:, :-1, 0])
        assert torch.equal(exp["c"][:, 1:], rollout["next", "estimate_c"][:, :-1, 0])


@pytest.mark.parametrize("replay_state", ["stored", "zero"])
def test_replayed_transitions_reproduce_the_online_estimates(replay_state):
    """With the weights that made them, replaying the stored experiences gives back the
    online estimates: the loss against those estimates is zero (and clearly not zero from a
    wrong state)."""
    cfg, laa, rollout = online_rollout(replay_state)
    batch = experiences(laa, rollout, 0, with_state=True)
    batch["target"] = rollout["estimate"].reshape(-1, 4)
    tcfg = {**cfg.train, **PAPER_LOSS}
    with torch.no_grad():
        assert float(make_loss_fn(laa, tcfg)(batch)) < 1e-6
        if replay_state == "stored":  # from zero state the replay no longer matches
            wrong = batch.clone()
            wrong["h"].zero_()
            wrong["c"].zero_()
            assert float(make_loss_fn(laa, tcfg)(wrong)) > 1e-2


def test_replayed_slices_reproduce_the_online_estimates():
    """Sequence replay from the stored state and y^(t0 - 1), estimate fed back inside the
    slice, across an episode start: the online estimates again."""
    cfg, laa, rollout = online_rollout("stored", slots=40)
    n, t = rollout.batch_size
    exp = experiences(laa, rollout, 0).reshape(n, t)
    exp["target"] = rollout["estimate"]
    seq_len, burn_in = 12, 3
    flat = exp.reshape(-1)  # env-major: env 1 starts at slot t, right after env 0 ends
    # slices with that episode start at each position 1 .. seq_len - 1
    across = [flat[t - k : t - k + seq_len] for k in range(1, seq_len)]
    assert all(bool(a["is_init"][k]) for k, a in enumerate(across, 1))
    batch = torch.cat([exp[:, 7 : 7 + seq_len].reshape(-1), *across])
    tcfg = {
        **cfg.train,
        **PAPER_LOSS,
        "replay": "sequence",
        "seq_len": seq_len,
        "burn_in": burn_in,
        "replay_state": "stored",
    }
    with torch.no_grad():
        assert float(make_loss_fn(laa, tcfg)(batch)) < 1e-6
        shifted = exp[:, 8 : 8 + seq_len].clone()
        shifted["target"] = exp[:, 7 : 7 + seq_len]["target"]  # y^(t-1) as the target
        assert float(make_loss_fn(laa, tcfg)(shifted.reshape(-1))) > 1e-2


def test_an_lAA_trained_on_a_noise_free_vehicle_estimates_y_t_not_y_t_plus_1(tmp_path):
    """Noise-free vehicle, p = 0.5, q = 1: half the slots bring a fresh measurement (age 0),
    where y(t) = y~(t) exactly. Trained on y(t), the LAA stays near y~ there; trained on
    y(t+1), it would learn to add the next slot's motion (error ~ |v| dt against y(t))."""
    cfg = cfg_of(
        "system.env.noise_var=0.0",
        "network.p=0.5",
        "network.q=1.0",
        "train.num_envs=16",
        "train.episodes=32",
        "train.episode_len=200",
        "train.updates_per_step=2",
        "train.checkpoint_every=0",
        "++train.loss_weighting=none",
    )
    laa = train(cfg, tmp_path).model.eval()
    env = make_run_env(cfg, num_envs=32, seed=99)
    env.append_transform(laa.make_tensordict_primer())
    torch.manual_seed(5)
    with torch.no_grad():
        roll = env.rollout(300, TensorDictSequential(laa, RandomPolicy(env.action_spec)))
    est, hold = roll["estimate"], roll[keys.RECEIVED_MEASUREMENT][..., :4]
    now, after = roll[keys.MEASUREMENT][..., :4], roll["next", keys.MEASUREMENT][..., :4]
    fresh = roll[keys.AGE][..., 0] == 0

    def rmse(err, mask=None):
        err = err.pow(2).sum(-1)
        return float((err if mask is None else err[mask]).mean().sqrt())

    # measured, seeds 0 / 1 / 2: age-0 error against y(t) 0.43 / 0.40 / 0.29 vs 0.80 / 0.73 /
    # 0.85 against y(t+1); trained on y(t+1) instead: 1.15 / 1.22 / 1.15 vs 0.58 / 0.61 / 0.56
    assert rmse(est - now, fresh) < 0.8 * rmse(est - after, fresh)
    # and it has learnt the motion: better than holding y~ (0.72 / 0.76 / 0.57 vs 1.40; trained
    # on y(t+1): 1.16 / 1.23 / 1.18)
    assert rmse(est - now) < 0.75 * rmse(hold - now)


def _sequence_cfg(cfg, seq_len: int, burn_in: int) -> dict:
    return {
        **cfg.train,
        **PAPER_LOSS,
        "replay": "sequence",
        "seq_len": seq_len,
        "burn_in": burn_in,
        "replay_state": "stored",
    }


@pytest.mark.parametrize("weighting", ["none", "hold", "age_power"])
def test_sequence_loss_by_hand(weighting):
    """FC2 with zero weights and bias b: y^ = y~[:4] + delta_scale * b at every slot, so the
    loss of a slice is a hand sum over its slots after the burn-in (mean over slots and
    slices of the squared error summed over components); ``hold`` weighting with a flat
    hold-error curve of 2 divides every term by 4; ``age_power`` (scale 10, power 1) weighs
    slice 1 (age 10) by 1/2 against slice 0 (age 0)."""
    cfg, laa, rollout = online_rollout("stored", slots=8, num_envs=2)
    if weighting == "hold":
        laa.hold_error.fill_(2.0)
    with torch.no_grad():
        laa.fc2.weight.zero_()
        laa.fc2.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))  # delta_scale 1 on p_x
    exp = experiences(laa, rollout, 0).reshape(2, 8)[:, :4].clone()
    exp["y_tilde"][..., :4] = 0.0
    exp["target"].zero_()
    exp["target"][..., 0] = torch.arange(4.0) + torch.arange(2.0)[:, None]  # t + slice index
    # slots 1..3 (burn-in 1): errors 1 - t - s: slice 0: 0, -1, -2; slice 1: -1, -2, -3
    exp["loss_age"] = torch.tensor([0.0, 10.0])[:, None, None].expand(2, 4, 1).clone()
    tcfg = {**_sequence_cfg(cfg, 4, 1), "loss_weighting": weighting}
    tcfg.update(loss_age_scale=10.0, loss_age_power=1.0)
    with torch.no_grad():
        loss = make_loss_fn(laa, tcfg)(exp.reshape(-1))
    expected = {
        "none": (0 + 1 + 4 + 1 + 4 + 9) / 6.0,
        "hold": (0 + 1 + 4 + 1 + 4 + 9) / 6.0 / 4.0,
        "age_power": (1.0 * (0 + 1 + 4) + 0.5 * (1 + 4 + 9)) / (3 * 1.0 + 3 * 0.5),
    }[weighting]
    torch.testing.assert_close(loss, torch.tensor(expected))


def test_sequence_gradient_stops_at_the_burn_in():
    """The burn-in only refreshes the state: the gradient of a slice whose last slot alone
    carries the loss is the gradient of that one step from the burned-in state."""
    cfg, laa, rollout = online_rollout("stored", slots=12, num_envs=3)
    seq_len, burn_in = 6, 5
    slices = experiences(laa, rollout, 0).reshape(3, 12)[:, 3 : 3 + seq_len].clone()
    slices["target"] = rollout[keys.MEASUREMENT][:, 3 : 3 + seq_len, :4]
    laa.zero_grad()
    make_loss_fn(laa, _sequence_cfg(cfg, seq_len, burn_in))(slices.reshape(-1)).backward()
    got = [p.grad.clone() for p in laa.parameters()]
    # the reference: burn in without a graph, then one differentiable step
    with torch.no_grad():
        prev, h, c = slices["prev"][:, 0], slices["h"][:, 0], slices["c"][:, 0]
        for t in range(burn_in):
            prev, h, c = laa.step(prev, slices["y_tilde"][:, t], slices["age"][:, t], h, c)
    laa.zero_grad()
    last = slices[:, burn_in]
    est, _, _ = laa.step(prev, last["y_tilde"], last["age"], h, c)
    (est - last["target"]).pow(2).sum(-1).mean().backward()
    for mine, ref in zip(got, [p.grad for p in laa.parameters()], strict=True):
        torch.testing.assert_close(mine, ref, rtol=1e-4, atol=1e-6)
