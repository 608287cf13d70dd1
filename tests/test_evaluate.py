"""Evaluation: the RMSE formula on a hand-computed case, noisy age only reaches estimators."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict

import laa_rl.episodes as episodes_mod
import laa_rl.evaluate as evaluate_mod
import laa_rl.train as train_mod
from laa_rl import keys
from laa_rl.baselines import baseline_names
from laa_rl.envs import make_env
from laa_rl.estimators.laa import LAA
from laa_rl.estimators.simple import DeadReckoningEstimator, HoldEstimator
from laa_rl.evaluate import config_for_checkpoint, evaluate_config
from laa_rl.scoring import Z95, evaluate, score

CONF = str(Path(__file__).resolve().parents[1] / "conf")
TINY = ["train=tiny", "eval=tiny", "logger.backend=none", "train.progress=false"]


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, *overrides])


class ScriptedEnv:
    """Two episodes, one state component: y(t) = t (episode 0) and 2 t (episode 1); a packet
    with the fresh measurement is received at slot 2 only (else y~ = y(0) = 0 is held)."""

    def __init__(self) -> None:
        self.t = 0

    def _td(self, t: int) -> TensorDict:
        y = torch.tensor([[t, 0.0], [2.0 * t, 0.0]])
        fresh = t == 2
        held = t >= 2  # y~ = y(2) from slot 2 on
        y_tilde = torch.tensor([[2.0, 0.0], [4.0, 0.0]]) if held else torch.zeros(2, 2)
        age = torch.full((2, 2), float(t - 2 if held else t))
        return TensorDict(
            {
                keys.MEASUREMENT: y,
                keys.RECEIVED_MEASUREMENT: y_tilde,
                keys.AGE: age,
                keys.RECEIVED: torch.full((2, 1), fresh),
                keys.IS_INIT: torch.full((2, 1), t == 0),
            },
            batch_size=[2],
        )

    def reset(self) -> TensorDict:
        self.t = 0
        return self._td(0)

    def step(self, td: TensorDict) -> TensorDict:
        self.t += 1
        td.set("next", self._td(self.t))
        return td


def test_hold_rmse_on_a_scripted_trajectory_equals_the_hand_computed_value():
    # hold errors y~ - y over slots 0..3: episode 0: 0, -1, 0, -1 -> MSE 2/4 = 0.5;
    # episode 1: 0, -2, 0, -2 -> MSE 8/4 = 2. RMSE = sqrt((0.5 + 2) / 2) = sqrt(1.25).
    hold = HoldEstimator(1, 2, out_key="estimate_hold")
    scores = evaluate(
        ScriptedEnv(), {"hold": hold}, num_slots=4, components=["x"], driver=lambda td: td
    )
    s = scores["hold"]
    assert s.rmse_total == pytest.approx(math.sqrt(1.25), rel=1e-12)
    assert s.rmse_components["x"] == pytest.approx(math.sqrt(1.25), rel=1e-12)
    half = Z95 * math.sqrt(((0.5 - 1.25) ** 2 + (2 - 1.25) ** 2) / 1) / math.sqrt(2)
    assert s.rmse_total_ci95 == pytest.approx(
        (math.sqrt(max(1.25 - half, 0)), math.sqrt(1.25 + half))
    )
    assert (s.num_episodes, s.num_slots) == (2, 4)


class ScriptedVehicle:
    """Two episodes of a vehicle moving along x with v_x(t) = t and p_x(t) = t (t - 1) / 2
    (episode 1: twice that), every slot of length 1; y~ is y(0) at slots 0-1, the packet of
    stamp 1 from slot 2 on (age 1, then 2), and the fresh y(4) at slot 4 (age 0)."""

    STAMPS = (0, 0, 1, 1, 4)  # stamp of y~ at slots 0..4

    def __init__(self) -> None:
        self.t = 0

    @staticmethod
    def y(t: int) -> torch.Tensor:
        one = torch.tensor([t * (t - 1) / 2, 0.0, float(t), 0.0, float(t > 0), 0.0])
        return torch.stack([one, 2 * one])

    def _td(self, t: int) -> TensorDict:
        stamp = self.STAMPS[t]
        return TensorDict(
            {
                keys.MEASUREMENT: self.y(t),
                keys.RECEIVED_MEASUREMENT: self.y(stamp),
                keys.AGE: torch.full((2, 2), float(t - stamp)),
                keys.RECEIVED: torch.full((2, 1), t in (2, 4)),
                keys.IS_INIT: torch.full((2, 1), t == 0),
            },
            batch_size=[2],
        )

    def reset(self) -> TensorDict:
        self.t = 0
        return self._td(0)

    def step(self, td: TensorDict) -> TensorDict:
        self.t += 1
        td.set("next", self._td(self.t))
        return td


VEHICLE = ["p_x", "p_y", "v_x", "v_y"]


@pytest.mark.parametrize("defer", [True, False])
def test_dead_reckoning_rmse_on_a_scripted_trajectory_by_hand(defer):
    # episode 0, slots 0..4: truth (p_x, v_x) = (0,0) (0,1) (1,2) (3,3) (6,4); dead reckoning
    # p~ + v~ age, v~: (0,0) (0,0) (0+1*1, 1) (0+1*2, 1) (6,4): errors p_x 0 0 0 -1 0,
    # v_x 0 -1 -1 -2 0: sums 1 and 6, MSE 0.2 and 1.2; episode 1 four times that
    dead = DeadReckoningEstimator(dt=1.0, out_key="estimate_dr")
    scores = evaluate(
        ScriptedVehicle(),
        {"dr": dead},
        num_slots=5,
        components=VEHICLE,
        driver=lambda td: td,
        defer=defer,
    )["dr"]
    assert scores.rmse_components == pytest.approx(
        {"p_x": math.sqrt(0.5), "p_y": 0.0, "v_x": math.sqrt(3.0), "v_y": 0.0}, rel=1e-12
    )
    assert scores.rmse_total == pytest.approx(math.sqrt((1.4 + 5.6) / 2), rel=1e-12)
    half = Z95 * math.sqrt((1.4 - 3.5) ** 2 + (5.6 - 3.5) ** 2) / math.sqrt(2)
    assert scores.rmse_total_ci95 == pytest.approx((0.0, math.sqrt(3.5 + half)))


def test_an_lAA_with_hand_set_weights_scores_by_hand():
    """FC2 with zero weights and bias b: y^ = y~[:4] + delta_scale * b at every slot, i.e.
    hold's estimate shifted by b = (0.5, 0, -0.5, 0) (delta_scale 1)."""
    laa = LAA(6, 4, feature_scale=[1.0] * 6, delta_scale=[1.0] * 4, out_key="estimate_laa")
    with torch.no_grad():
        laa.fc2.weight.zero_()
        laa.fc2.bias.copy_(torch.tensor([0.5, 0.0, -0.5, 0.0]))
    scores = evaluate(
        ScriptedVehicle(), {"laa": laa}, num_slots=5, components=VEHICLE, driver=lambda td: td
    )["laa"]
    # hold's errors, episode 0: p_x 0 0 -1 -3 0, v_x 0 -1 -1 -2 0 (episode 1: twice that);
    # plus b: p_x sums 7.25 and 33.25, v_x sums 11.25 and 33.25, over 5 slots
    mse_px, mse_vx = [7.25 / 5, 33.25 / 5], [11.25 / 5, 33.25 / 5]
    assert scores.rmse_components["p_x"] == pytest.approx(math.sqrt(sum(mse_px) / 2), rel=1e-6)
    assert scores.rmse_components["v_x"] == pytest.approx(math.sqrt(sum(mse_vx) / 2), rel=1e-6)
    assert scores.rmse_components["p_y"] == scores.rmse_components["v_y"] == 0.0
    total = (mse_px[0] + mse_vx[0] + mse_px[1] + mse_vx[1]) / 2
    assert scores.rmse_total == pytest.approx(math.sqrt(total), rel=1e-6)


def test_evaluation_episodes_are_not_training_episodes(monkeypatch, tmp_path):
    """Every env that training builds (the scale warm-up, the training rounds) starts from
    other initial states than the evaluation's (eval.seed_offset), even with as many envs."""
    starts: dict[str, list[tuple]] = {"train": [], "eval": []}
    phase = {"now": "train"}
    real = train_mod.make_run_env

    def recording_make_run_env(*args, **kwargs):
        env = real(*args, **kwargs)
        reset = env.reset

        def recording_reset(*a, **k):
            td = reset(*a, **k)
            starts[phase["now"]] += [tuple(row) for row in td[keys.MEASUREMENT].tolist()]
            return td

        env.reset = recording_reset
        return env

    # the training rounds, the scale warm-up, the evaluation
    for module in (train_mod, episodes_mod, evaluate_mod):
        monkeypatch.setattr(module, "make_run_env", recording_make_run_env)
    cfg = cfg_of("eval.baselines=[hold]")
    assert cfg.train.num_envs == cfg.eval.num_episodes  # the same batch: no help from shapes
    result = train_mod.train(cfg, tmp_path)
    phase["now"] = "eval"
    evaluate_config(cfg, result.model.eval())
    assert len(starts["train"]) >= 2 * cfg.train.num_envs and starts["eval"]
    assert not set(starts["eval"]) & set(starts["train"])


def test_each_eval_network_is_the_one_evaluated():
    """A setting of ``eval.networks`` scores as the same network given as the training
    network (same held-out episodes): the entry, not the training network, is simulated."""
    nets = [{"mode": "fixed", "p": 0.02, "q": 0.3}, {"mode": "fixed", "p": 0.25, "q": 0.3}]
    spec = "eval.networks=[{mode:fixed,p:0.02,q:0.3},{mode:fixed,p:0.25,q:0.3}]"
    both = evaluate_config(cfg_of(spec, "eval.baselines=[hold]"), None)["settings"]
    assert [s["network"] for s in both] == nets
    for setting, net in zip(both, nets, strict=True):
        alone = cfg_of(f"network.p={net['p']}", f"network.q={net['q']}", "eval.baselines=[hold]")
        single = evaluate_config(alone, None)["settings"][0]
        assert setting["estimators"] == single["estimators"], net
    # and the two settings do differ (hold's error grows with the age)
    assert both[0]["estimators"]["hold"]["rmse_total"] > both[1]["estimators"]["hold"]["rmse_total"]


def test_score_total_is_root_of_summed_component_mses():
    # two episodes, two components, sums of squared errors over 2 slots
    sums = torch.tensor([[2.0, 4.0], [6.0, 0.0]])
    s = score(sums, 2, ["a", "b"])
    # per-episode MSE: [1, 2] and [3, 0]; totals 3 and 3
    assert s.rmse_components == pytest.approx({"a": math.sqrt(2.0), "b": math.sqrt(1.0)})
    assert s.rmse_total == pytest.approx(math.sqrt(3.0))
    assert s.rmse_total_ci95 == pytest.approx((math.sqrt(3.0), math.sqrt(3.0)))  # std 0
    with pytest.raises(ValueError, match="episodes, 3"):
        score(sums, 2, ["a", "b", "c"])


def test_noisy_age_leaves_truth_true_age_and_packets_untouched():
    net = {"mode": "fixed", "p": 0.1, "q": 0.3}
    runs = {}
    for noisy in (True, False):
        env = make_env({"name": "linear_vehicle"}, net, {"noisy_age": noisy}, num_envs=4, seed=3)
        torch.manual_seed(0)
        runs[noisy] = env.rollout(200, break_when_any_done=False)
    for key in (keys.MEASUREMENT, keys.STATE, keys.AGE, keys.RECEIVED_MEASUREMENT, keys.RECEIVED):
        assert torch.equal(runs[True].get(key), runs[False].get(key)), key
    noisy, true = runs[True].get(keys.NOISY_AGE), runs[True].get(keys.AGE)
    aged = true > 0
    assert bool((noisy[aged] != true[aged]).any())
    assert bool((noisy >= 0).all())


def test_every_estimator_runs_per_age_key_in_one_pass_and_hold_ignores_the_age():
    cfg = cfg_of(
        "eval.num_episodes=6",
        "eval.episode_len=150",
        "eval.age_keys=[age,noisy_age]",
        "eval.baselines=[hold,kalman_noise,kalman_held]",
    )
    laa = LAA(6, 4, feature_scale=[1.0] * 6, delta_scale=[1.0] * 4, carry_lstm_state=False)
    with torch.no_grad():  # make the LAA read its age input strongly
        laa.lstm.weight_ih.normal_(0.0, 1.0)
        laa.fc2.weight.normal_(0.0, 1.0)
    metrics = evaluate_config(cfg, laa)
    by_key = {s["age_key"]: s for s in metrics["settings"]}
    assert set(by_key) == {"age", "noisy_age"}
    assert by_key["age"]["seconds"] == by_key["noisy_age"]["seconds"]  # one shared pass
    true, noisy = by_key["age"]["estimators"], by_key["noisy_age"]["estimators"]
    assert set(true) == set(noisy) == {"laa", "hold", "kalman_noise", "kalman_held"}
    # same trajectories and packets: the age-blind hold scores exactly the same
    assert noisy["hold"] == true["hold"]
    for name in ("laa", "kalman_held"):  # these read the age they were built with
        assert noisy[name]["rmse_total"] != true[name]["rmse_total"], name
    assert metrics["eval"]["num_episodes"] == 6 and metrics["run"]["use_age"] is True


def test_baselines_per_system_mapping_and_defaults():
    mapping = "eval.baselines={linear_vehicle:[hold,kalman_held],cartpole:[ukf_held]}"
    assert baseline_names(cfg_of(mapping)) == ["hold", "kalman_held"]
    assert baseline_names(cfg_of(mapping, "system=cartpole")) == ["ukf_held"]
    assert baseline_names(cfg_of()) == ["hold", "kalman_noise"]  # system.baselines
    known = baseline_names(cfg_of("age.known_control=true"))
    assert known == list(cfg_of().system.baselines_known_control)
    with pytest.raises(ValueError, match="no entry for system 'cartpole'"):
        baseline_names(cfg_of("eval.baselines={linear_vehicle:[hold]}", "system=cartpole"))
    with pytest.raises(ValueError, match="unknown baseline"):
        baseline_names(cfg_of("eval.baselines=[nope]"))
    # the eval section's own rule (laa_rl.settings.EvalSettings), as validate_config words it
    with pytest.raises(ValueError, match=r"eval.age_keys=\['true_age'\]: \['true_age'\] not among"):
        evaluate_config(cfg_of("eval.age_keys=[true_age]", "eval.baselines=[hold]"), None)


def test_checkpoint_config_defines_the_model_and_the_command_the_eval():
    command = cfg_of("train.enabled=false", "eval.episode_len=7", "network.p=0.2")
    stored = OmegaConf.to_container(cfg_of("system=cartpole", "estimator.use_age=false"))
    merged = config_for_checkpoint(command, stored)
    assert merged.system.name == "cartpole" and merged.estimator.use_age is False
    assert merged.network.p == 0.1  # the checkpoint's training network
    assert merged.eval.episode_len == 7 and merged.train.enabled is False
    assert config_for_checkpoint(command, None) is command


def test_eval_noisy_age_model_sets_the_test_age_not_the_checkpoints():
    """``eval.noisy_age_model`` draws the test's noisy age with that model whatever the
    checkpoint was trained with: a per-packet checkpoint tested ``per_slot`` scores exactly
    as a per-slot run on the same episodes, and differently from its own model."""
    base = ("eval.baselines=[kalman_noise]", "eval.age_keys=[noisy_age]")

    def kf_noisy(*overrides: str) -> tuple[float, str]:
        setting = evaluate_config(cfg_of(*base, *overrides), None)["settings"][0]
        return setting["estimators"]["kalman_noise"]["rmse_total"], setting["noisy_age_model"]

    stored = OmegaConf.to_container(cfg_of("age.noisy_age_model=per_packet"))
    command = cfg_of(*base, "train.enabled=false", "eval.noisy_age_model=per_slot")
    merged = config_for_checkpoint(command, stored)
    assert merged.age.noisy_age_model == "per_packet"  # the checkpoint's own
    tested = evaluate_config(merged, None)["settings"][0]
    per_slot, model = kf_noisy("age.noisy_age_model=per_slot")
    assert model == tested["noisy_age_model"] == "per_slot"
    assert tested["estimators"]["kalman_noise"]["rmse_total"] == per_slot
    per_packet, model = kf_noisy("age.noisy_age_model=per_packet")
    assert model == "per_packet" and per_packet != per_slot
    # null (the default): as trained
    assert kf_noisy("age.noisy_age_model=per_packet", "eval.noisy_age_model=null")[0] == per_packet


def test_eval_noisy_age_model_refuses_an_unknown_model():
    from laa_rl.runs.validate import validate_config

    with pytest.raises(ValueError, match=r"eval.noisy_age_model='per_hour' is not one of"):
        validate_config(cfg_of("eval.noisy_age_model=per_hour"))
