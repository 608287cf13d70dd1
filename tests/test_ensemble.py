"""The ensemble trainer (laa_rl.ensemble): K LAAs in one batched update, each model what its
lone run is, each run directory what its lone run writes."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

import laa_rl.ensemble.trainer as trainer_mod
from laa_rl.ensemble import StackedLAA, check_batchable, train_ensemble
from laa_rl.ensemble.replay import StackedReplay
from laa_rl.ensemble.stacked_loss import make_stacked_loss
from laa_rl.estimators.laa import LAA
from laa_rl.factories import make_replay_buffer
from laa_rl.losses import make_loss_fn
from laa_rl.settings import TrainSettings
from laa_rl.train import DivergedError, NonFiniteLossError, TrainResult, train

CONF = str(Path(__file__).resolve().parents[1] / "conf")
SMALL = [
    "train=tiny",
    "eval=tiny",
    "logger.backend=none",
    "train.episodes=16",
    "train.episode_len=50",
]


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=[*SMALL, *overrides])


def _members(k: int, carry: bool, **settings) -> list[LAA]:
    out = []
    for i in range(k):
        torch.manual_seed(i)
        laa = LAA(6, 4, invariant_components=[0, 1], carry_lstm_state=carry, **settings)
        with torch.no_grad():  # each model its own scales and hold-error curve
            laa.feature_scale.uniform_(0.5, 2.0)
            laa.delta_scale.uniform_(0.5, 2.0)
            laa.hold_error.uniform_(0.5, 2.0)
        laa.scale_given.fill_(True)
        out.append(laa)
    return out


#: (LAA settings, train settings): the default, then every other loss and input form
LOSS_CASES = [
    ({}, {}),
    ({}, {"loss_hold_power": 0.5}),
    ({"increment_scale": "age", "age_transform": "log1p"}, {"loss_weighting": "none"}),
    ({"parameterisation": "raw"}, {"loss_weighting": "none", "loss_units": "measurement"}),
    ({"use_age": False}, {"loss_weighting": "age_power"}),
    ({}, {"loss_weighting": "age_power", "loss_units": "measurement"}),
]


@pytest.mark.parametrize("carry", [False, True])
@pytest.mark.parametrize(("laa_settings", "loss_settings"), LOSS_CASES)
def test_the_batched_step_loss_and_gradients_are_each_lone_models(
    carry, laa_settings, loss_settings
):
    members = _members(3, carry, **laa_settings)
    stacked = StackedLAA(members)
    gen = torch.Generator().manual_seed(0)
    k, b = 3, 64
    prev, y_tilde = torch.randn(k, b, 4, generator=gen), torch.randn(k, b, 6, generator=gen)
    age = torch.rand(k, b, 2, generator=gen) * 80
    h, c = torch.randn(k, b, 64, generator=gen), torch.randn(k, b, 64, generator=gen)
    if not carry:  # the LAA zeroes (h, c) every slot: the batched cell relies on that
        h, c = torch.zeros_like(h), torch.zeros_like(c)
    use_age = members[0].use_age
    est, h1, c1 = stacked.step(prev, y_tilde, age if use_age else None, h, c)
    for i, laa in enumerate(members):
        ref = laa.step(prev[i], y_tilde[i], age[i] if use_age else None, h[i], c[i])
        for got, want in zip((est[i], h1[i], c1[i]), ref, strict=True):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    tcfg = replace(
        TrainSettings.from_config(cfg_of().train),
        loss_units="increment",
        loss_weighting="hold",
        loss_hold_power=None,
        replay="transition",
        replay_state="stored" if carry else "zero",
    )
    tcfg = replace(tcfg, **loss_settings)
    batch = TensorDict(
        prev=prev, y_tilde=y_tilde, age=age, h=h, c=c, loss_age=age[..., :1],
        target=torch.randn(k, b, 4, generator=gen), batch_size=[k, b],
    )  # fmt: skip
    losses = make_stacked_loss(stacked, tcfg)(batch)
    losses.sum().backward()
    for i, laa in enumerate(members):
        lone = make_loss_fn(laa, tcfg)(batch[i])
        lone.backward()
        torch.testing.assert_close(losses[i], lone, rtol=1e-5, atol=1e-6)
        for name, param in laa.named_parameters():
            grad = stacked.stacked[name.replace(".", "__")].grad
            if grad is None:  # weight_hh off the graph at zero state: the lone grad is 0
                assert not carry and name == "net.lstm.weight_hh"
                assert param.grad.abs().max() == 0
            else:
                torch.testing.assert_close(grad[i], param.grad, rtol=1e-4, atol=1e-6)


def test_the_vmapped_loss_is_the_batched_one():
    """StackedLAA.vmapped (any function of one LAA, model k's tensors in each call) gives
    the batched losses."""
    members = _members(2, False)
    stacked = StackedLAA(members)
    tcfg = TrainSettings.from_config(cfg_of().train)
    gen = torch.Generator().manual_seed(1)
    batch = TensorDict(
        prev=torch.randn(2, 16, 4, generator=gen), y_tilde=torch.randn(2, 16, 6, generator=gen),
        age=torch.rand(2, 16, 2, generator=gen) * 30, target=torch.randn(2, 16, 4, generator=gen),
        batch_size=[2, 16],
    )  # fmt: skip
    batch["loss_age"] = batch["age"][..., :1]
    lone_loss = make_loss_fn(stacked.template, tcfg)
    vmapped = stacked.losses(lambda laa, data: lone_loss(data), batch)
    torch.testing.assert_close(vmapped, make_stacked_loss(stacked, tcfg)(batch))


def test_export_is_exactly_a_lone_laas_state_dict():
    members = _members(2, False)
    stacked = StackedLAA(members)
    for i, laa in enumerate(members):
        exported = stacked.export(i)
        assert list(exported) == list(laa.state_dict())
        for key, value in laa.state_dict().items():
            assert torch.equal(exported[key], value), key
    fresh = LAA(6, 4, invariant_components=[0, 1], carry_lstm_state=False)
    stacked.load_member(0, members[1].state_dict())
    assert torch.equal(stacked.to_laa(0, fresh).fc2.weight, members[1].fc2.weight)


def test_the_replay_rows_are_lone_buffers():
    """Model k's row, exported, is the buffer a lone run builds from the same writes
    (including the wrap-around), and reads back."""
    tcfg = replace(
        TrainSettings.from_config(cfg_of().train), buffer_size=7, replay="transition", batch_size=4
    )
    replay, lone = StackedReplay(2, 7), [make_replay_buffer(tcfg) for _ in range(2)]
    for chunk in range(3):  # 3 x 4 writes into 7 cells
        data = TensorDict(x=torch.arange(8.0).reshape(2, 4) + 10 * chunk, batch_size=[2, 4])
        replay.extend(data)
        for i in range(2):
            lone[i].extend(data[i].clone())
    for i in range(2):
        state = replay.member_state_dict(i, tcfg)
        want = lone[i].state_dict()
        assert state["_writer"] == want["_writer"]
        assert torch.equal(state["_storage"]["_storage"]["x"], want["_storage"]["_storage"]["x"])
    back = StackedReplay(2, 7)
    for i in range(2):
        back.load_member(i, lone[i].state_dict(), tcfg)
    for i in range(2):
        assert torch.equal(back.member_data(i)["x"], replay.member_data(i)["x"])
        assert torch.equal(replay.gather(torch.tensor([[0, 6], [1, 2]]))["x"][i],
                           replay.member_data(i)["x"][[0, 6] if i == 0 else [1, 2]])  # fmt: skip
    assert (back.cursor, back.length) == (replay.cursor, replay.length) == (5, 7)
    # each row is drawn by its own generator as TorchRL's RandomSampler draws
    gens = [torch.Generator().manual_seed(s) for s in (1, 2)]
    cells = replay.sample_indices(gens, 5)
    for i, seed in enumerate((1, 2)):
        torch.manual_seed(seed)
        assert torch.equal(cells[i], torch.randint(0, 7, (5,)))


def _state(laa: LAA) -> dict:
    return {k: v.clone() for k, v in laa.state_dict().items()}


def test_separate_collection_trains_each_model_as_its_lone_run(tmp_path):
    """Same seed, same config: the ensemble's models are the lone runs' to float rounding
    (the experiences, mini-batches, Adam steps and checkpoints alike)."""
    cfgs = [cfg_of("seed=3"), cfg_of("seed=5", "network.p=0.2", "network.q=0.5")]
    lone = [train(cfg, tmp_path / f"lone{i}") for i, cfg in enumerate(cfgs)]
    dirs = [tmp_path / "e0", tmp_path / "e1"]
    results = train_ensemble(cfgs, dirs, collect="separate")
    for solo, ens, run_dir, lone_dir in zip(lone, results, dirs, ("lone0", "lone1"), strict=True):
        assert ens.counters == solo.counters and ens.counters.updates > 50
        for key, value in _state(solo.model).items():
            torch.testing.assert_close(ens.model.state_dict()[key], value, rtol=1e-4, atol=1e-5)
        assert ens.losses == pytest.approx(solo.losses, rel=1e-4)
        a = torch.load(tmp_path / lone_dir / "checkpoint.pt", weights_only=False)
        b = torch.load(run_dir / "checkpoint.pt", weights_only=False)
        assert a.keys() == b.keys() and a["signature"] == b["signature"]
        assert a["counters"] == b["counters"] and a["config"] == b["config"]
        assert a["optimizer"]["param_groups"] == b["optimizer"]["param_groups"]
        for i, state in a["optimizer"]["state"].items():
            for name, value in state.items():
                torch.testing.assert_close(
                    b["optimizer"]["state"][i][name], value, atol=1e-5, rtol=1e-4
                )
        n = a["buffer"]["_storage"]["_len"]
        assert a["buffer"]["_writer"] == b["buffer"]["_writer"]
        for key, value in a["buffer"]["_storage"]["_storage"].items():
            stored = b["buffer"]["_storage"]["_storage"][key][:n]
            torch.testing.assert_close(stored, value[:n], rtol=1e-4, atol=1e-4, msg=key)
        assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])


def test_shared_collection_gives_each_model_its_own_network(tmp_path):
    """One env batch: model k's envs run model k's (p, q), seen in what it stores."""
    cfgs = [cfg_of("network.p=0.5", "network.q=0.9"), cfg_of("seed=1", "network.p=0.02")]
    results = train_ensemble(cfgs, [tmp_path / "a", tmp_path / "b"])
    ages = []
    for run_dir in ("a", "b"):
        ckpt = torch.load(tmp_path / run_dir / "checkpoint.pt", weights_only=False)
        n = ckpt["buffer"]["_storage"]["_len"]
        ages.append(ckpt["buffer"]["_storage"]["_storage"]["loss_age"][:n].mean().item())
    # stationary mean ages 1.2 slots (p = 0.5, q = 0.9) and 49 (p = 0.02, q = 0.9); the
    # 50-slot episodes from a reset (age 0) keep the second one lower
    assert ages[0] < 4 and ages[1] > 10
    # each model's scales are fitted on its own network's warm-up: the hold error of the
    # stale network (its increments) is the larger
    small, large = (r.model.delta_scale for r in results)
    assert bool((small < large).all()), (small, large)
    assert all(r.counters.updates > 50 for r in results)


def test_a_killed_ensemble_resumes_every_model_exactly(tmp_path, monkeypatch):
    """Killed between the two models' checkpoints of round 2: the first resumes from its
    previous checkpoint, both from round 1, and end as an uninterrupted ensemble."""
    cfgs = [cfg_of("train.episodes=24"), cfg_of("seed=2", "train.episodes=24", "network.p=0.2")]
    whole = train_ensemble(cfgs, [tmp_path / "w0", tmp_path / "w1"])
    real_checkpoint = trainer_mod._Loop._checkpoint
    calls = []

    def killed_at_the_third_write(self, k, member):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(k)
        real_checkpoint(self, k, member)

    dirs = [tmp_path / "k0", tmp_path / "k1"]
    monkeypatch.setattr(trainer_mod._Loop, "_checkpoint", killed_at_the_third_write)
    with pytest.raises(KeyboardInterrupt):
        train_ensemble(cfgs, dirs)
    monkeypatch.setattr(trainer_mod._Loop, "_checkpoint", real_checkpoint)
    rounds = [
        torch.load(d / "checkpoint.pt", weights_only=False)["counters"]["round"] for d in dirs
    ]
    assert rounds == [2, 1]
    resumed = train_ensemble(cfgs, dirs)
    for a, b in zip(whole, resumed, strict=True):
        assert b.resumed and b.counters == a.counters
        for key, value in a.model.state_dict().items():
            assert torch.equal(b.model.state_dict()[key], value), key
    # and a lone run resumes an ensemble's checkpoint: finished, nothing retrained
    lone = train(cfgs[0], dirs[0])
    assert lone.resumed and lone.counters == whole[0].counters
    assert torch.equal(lone.model.fc2.weight, whole[0].model.fc2.weight)


def test_models_of_different_episode_plans_train_together_as_their_lone_runs(tmp_path):
    """p = 0.297 lengthens the episodes (mean age x 8 > 50 slots): 1 x 100 slots against
    2 x 50; chunk_len 25 divides both, so they share the chunks and reset apart."""
    plan = ("train.episode_len_mean_ages=8", "train.chunk_len=25")
    cfgs = [cfg_of(*plan, "network.p=0.5", "network.q=0.9"), cfg_of(*plan, "network.p=0.297")]
    lone = [train(cfg, tmp_path / f"lone{i}") for i, cfg in enumerate(cfgs)]
    assert [r.counters.round for r in lone] == [2, 1]
    results = train_ensemble(cfgs, [tmp_path / "e0", tmp_path / "e1"], collect="separate")
    for solo, ens in zip(lone, results, strict=True):
        assert ens.counters == solo.counters
        for key, value in solo.model.state_dict().items():
            torch.testing.assert_close(ens.model.state_dict()[key], value, rtol=1e-4, atol=1e-5)
    shared = train_ensemble(cfgs, [tmp_path / "s0", tmp_path / "s1"])
    # the same plan; the first loss (the divergence test's unit) is of other draws
    counts = [replace(r.counters, first_loss=None) for r in shared]
    assert counts == [replace(r.counters, first_loss=None) for r in lone]
    assert all(r.counters.first_loss > 0 for r in shared)


def test_a_nan_in_one_model_stops_that_model_only(tmp_path, monkeypatch):
    cfgs = [cfg_of("seed=3"), cfg_of("seed=4", "network.p=0.2")]
    reference = train_ensemble(cfgs[:1] * 2, [tmp_path / "r0", tmp_path / "r1"], collect="separate")
    calls = []

    def poisoned(stacked, train):
        real = make_stacked_loss(stacked, train)

        def losses_of(batch):
            losses = real(batch)
            calls.append(1)
            if len(calls) >= 40:  # model 1 diverges at its 40th update
                losses = torch.where(torch.arange(len(losses)) == 1, math.nan, losses)
            return losses

        return losses_of

    monkeypatch.setattr(trainer_mod, "make_stacked_loss", poisoned)
    dirs = [tmp_path / "a", tmp_path / "b"]
    results = train_ensemble([cfgs[0], cfgs[1]], dirs, collect="separate")
    assert isinstance(results[1], NonFiniteLossError)
    assert "at update 40" in str(results[1])
    ok = results[0]
    assert ok.counters == reference[0].counters  # model 0 trained to the end ...
    for key, value in reference[0].model.state_dict().items():  # ... unaffected by model 1
        torch.testing.assert_close(ok.model.state_dict()[key], value, rtol=1e-5, atol=1e-6)
    b = torch.load(dirs[1] / "checkpoint.pt", weights_only=False)
    assert b["counters"]["updates"] < 40  # model 1 keeps its last good checkpoint


def test_an_exploding_loss_in_one_model_stops_that_model_only(tmp_path, monkeypatch):
    """divergence.loss_factor as in a lone run: a finite loss 1e12 x the first stops it."""
    calls = []

    def exploding(stacked, train):
        real = make_stacked_loss(stacked, train)

        def losses_of(batch):
            losses = real(batch)
            calls.append(1)
            if len(calls) >= 30:  # model 1's loss explodes (finite) at its 30th update
                losses = torch.where(torch.arange(len(losses)) == 1, losses * 1e12, losses)
            return losses

        return losses_of

    monkeypatch.setattr(trainer_mod, "make_stacked_loss", exploding)
    cfgs = [cfg_of("seed=3"), cfg_of("seed=4", "network.p=0.2")]
    results = train_ensemble(cfgs, [tmp_path / "a", tmp_path / "b"], collect="separate")
    assert isinstance(results[1], DivergedError)
    assert not isinstance(results[1], NonFiniteLossError)
    assert "at update 30" in str(results[1]) and "divergence.loss_factor" in str(results[1])
    assert isinstance(results[0], TrainResult)


def test_jobs_that_cannot_batch_are_refused_naming_the_setting():
    with pytest.raises(ValueError, match="train.lr"):
        check_batchable([cfg_of(), cfg_of("train.lr=0.01")])
    plan = ("train.episode_len_mean_ages=8", "train.chunk_len=30")  # 30 divides no episode
    with pytest.raises(ValueError, match="episode plan"):  # the mean age lengthens episodes
        fast = ("network.p=0.5", "network.q=0.9")
        check_batchable([cfg_of(*plan, *fast), cfg_of("network.p=0.297", *plan)])
    with pytest.raises(ValueError, match="replay"):
        check_batchable([cfg_of("train.replay=sequence"), cfg_of("train.replay=sequence")])
    with pytest.raises(ValueError, match="collect"):
        train_ensemble([cfg_of()], ["x"], collect="joint")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_the_ensemble_trains_on_cuda_float32(tmp_path):
    cfgs = [cfg_of("device=cuda"), cfg_of("device=cuda", "seed=1", "network.p=0.2")]
    results = train_ensemble(cfgs, [tmp_path / "a", tmp_path / "b"])
    for result in results:
        assert result.counters.updates > 50
        assert result.model.fc2.weight.device.type == "cuda"
        assert result.model.fc2.weight.dtype == torch.float32
        assert all(math.isfinite(v) for v in result.losses)


def test_the_shared_warm_up_in_pieces_fits_what_one_rollout_fits(tmp_path, monkeypatch):
    """The warm-up's slots run in pieces of bounded memory: the same episodes, the same
    fitted scales, as one rollout of all its slots."""
    cfgs = [cfg_of("train.scaling_envs=8", "train.scaling_warmup=30", f"seed={s}") for s in (1, 2)]
    fitted = []
    for envs_slots in (10**6, 16 * 7, 16 * 29):  # one piece; 7 slots a piece; 29 and 1
        monkeypatch.setattr(trainer_mod, "WARMUP_ENV_SLOTS", envs_slots)
        members, _, _ = trainer_mod._build(cfgs, [tmp_path / "a", tmp_path / "b"], "shared", 4)
        trainer_mod.shared_scaling(members)
        fitted.append([dict(m.laa.state_dict()) for m in members])
    for pieces in fitted[1:]:
        for one, cut in zip(fitted[0], pieces, strict=True):
            for key in ("net.feature_scale", "net.delta_scale", "net.hold_error"):
                assert torch.equal(one[key], cut[key]), key
    assert not torch.equal(fitted[0][0]["net.delta_scale"], fitted[0][1]["net.delta_scale"])
