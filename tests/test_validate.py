"""The whole composed config is checked before any work, each error naming the setting as
the user wrote it."""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from laa_rl import keys
from laa_rl.baselines import baseline_names
from laa_rl.envs import make_env
from laa_rl.factories import make_laa, make_run_env
from laa_rl.network import average_age
from laa_rl.runs import jobs
from laa_rl.runs.validate import (
    FLAGS,
    check_command_line,
    check_output_dir,
    colliding_seed_offsets,
    integer,
    validate_config,
)
from laa_rl.settings import SCALING_SEED_OFFSET

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
TINY = ["train=tiny", "eval=tiny", "logger.backend=none", "train.progress=false"]


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, *overrides])


BAD = [
    ("eval.num_episodes=-3", "eval.num_episodes=-3 must be an integer >= 1"),
    ("eval.num_episodes=abc", "eval.num_episodes='abc' must be an integer >= 1"),
    ("eval.episode_len=0", "eval.episode_len=0 must be an integer >= 1"),
    ("eval.age_keys=[bogus]", "eval.age_keys=['bogus']: ['bogus'] not among ('age', 'noisy_age')"),
    ("eval.age_keys=[]", "eval.age_keys=[] must be a non-empty list"),
    ("eval.age_keys=[age,age]", "eval.age_keys=['age', 'age'] lists an age key twice"),
    ("eval.baselines=[bogus]", "eval.baselines=['bogus']: unknown baseline(s) ['bogus']"),
    (
        "eval.baselines=[ukf_held]",
        "eval.baselines=['ukf_held'] on system linear_vehicle: ukf_held needs system cartpole",
    ),
    (
        "eval.baselines={cartpole:[hold]}",
        "eval.baselines={'cartpole': ['hold']}: eval.baselines has no entry for system",
    ),
    (
        "eval.networks=[{mode:fixed,p:0.5,q:0.3}]",
        "eval.networks[0]={'mode': 'fixed', 'p': 0.5, 'q': 0.3}: the queue is unstable",
    ),
    ("eval.networks=[0.3]", "eval.networks[0]=0.3 must be a network setting"),
    ("eval.networks=[]", "eval.networks=[] must be a non-empty list"),
    ("eval.seed_offset=-1", "eval.seed_offset=-1 must be an integer >= 0"),
    ("train.episodes=2.5", "train.episodes=2.5 must be an integer >= 1"),
    ("train.episode_len_min=0", "train.episode_len_min=0 must be an integer >= 1"),
    ("train.episode_len_min=2.5", "train.episode_len_min=2.5 must be an integer >= 1"),
    ("train.loss_hold_power=2", "train.loss_hold_power=2 must be in (0, 1] (or null: 1)"),
    ("train.lr=-1", "train.lr=-1 must be a finite number > 0"),
    ("train.lr_schedule=steps", "train.lr_schedule='steps' is not one of"),
    ("train.buffer_size=100", "train.buffer_size=100 < train.learning_starts=256"),
    (
        "network.p=0.5",
        "network={'mode': 'fixed', 'p': 0.5, 'q': 0.3}: the queue is unstable unless p < q "
        "(utilisation p/q < 1) or q = 1, got p=tensor([0.5000]), q=tensor([0.3000]); set "
        "+network.allow_unstable=true to simulate it anyway",
    ),
    ("system.env.dt=-1", "system=linear_vehicle, system.env={'dt': -1"),
    (
        "system.env.dt=fast",
        "system=linear_vehicle, system.env={'dt': 'fast', 'noise_var': 0.2, 'accel_max': 3.0, "
        "'pos_limit': 1000.0, 'vel_limit': 10.0}: dt must be a number in (0, inf), got 'fast'",
    ),
    ("estimator.hidden_size=0", "estimator.hidden_size=0 must be an integer >= 1"),
    ("estimator.age_key=true_age", "estimator.age_key='true_age' is not one of"),
    ("seed=-1", "seed=-1 must be an integer >= 0"),
    ("num_threads=0", "num_threads=0 must be an integer >= 1"),
    ("logger.backend=mlflow", "logger.backend='mlflow' is not one of"),
    ("allow_config_change=maybe", "allow_config_change='maybe' must be true or false"),
    # flags: a boolean, as YAML reads one
    ("estimator.use_age=maybe", "estimator.use_age='maybe' must be true or false"),
    ("age.known_control=maybe", "age.known_control='maybe' must be true or false"),
    ("train.enabled=2", "train.enabled=2 must be true or false"),
    ("train.progress=maybe", "train.progress='maybe' must be true or false"),
    ("train.save_buffer=keep", "train.save_buffer='keep' must be true or false"),
    ("train.resume=maybe", "train.resume='maybe' is not one of ('auto', True, False)"),
    # settings that make no sense
    ("train.lr_min=0.1", "train.lr_min=0.1 must be a finite number >= 0 and <= 0.001 (train.lr="),
    ("eval.seed_offset=0", "eval.seed_offset=0 must be an integer >= 1 other than [7919]: "),
    ("eval.seed_offset=7919", "eval.seed_offset=7919 must be an integer >= 1 other than [7919]"),
    ("estimator.hidden_size=1.5", "estimator.hidden_size=1.5 must be an integer >= 1"),
    ("train.seq_len=2.5", "train.seq_len=2.5 must be an integer >= 1"),
    # tiny: 8 envs x 25-slot chunks until 256 experiences: 400 held at the first update
    ("train.batch_size=401", "train.batch_size=401 (the batch: 401 samples) > the 400 experiences"),
    ("train.snapshot_updates=[-1]", "train.snapshot_updates[0]=-1 must be an integer >= 1"),
    ("train.snapshot_updates=[0]", "train.snapshot_updates[0]=0 must be an integer >= 1"),
    ("train.snapshot_updates=[5,3]", "train.snapshot_updates=[5, 3] must be strictly increasing"),
    ("train.snapshot_updates=[5,5]", "train.snapshot_updates=[5, 5] must be strictly increasing"),
    ("train.snapshot_updates=[a]", "train.snapshot_updates[0]='a' must be an integer >= 1"),
    ("train.snapshot_updates=10", "train.snapshot_updates=10 must be a list of gradient-step"),
    ("train.max_grad_norm=big", "train.max_grad_norm='big' must be a finite number > 0 (or null"),
    ("train.episode_len_mean_ages=a", "train.episode_len_mean_ages='a' must be a finite number"),
    # per-env lists: the batches they must match, and the evaluation they cannot be
    (
        "network.p=[0.1,0.1]",
        "network.p=[0.1, 0.1] is a per-env list of 2 entries: it needs one entry per env of "
        "every batch the training network runs in: train.num_envs=8 (the training rounds), "
        "train.scaling_envs=256 (the scale warm-up). Set train.num_envs=2 and "
        "train.scaling_envs=2, or give network.p one value",
    ),
    ("network.q=[0.3,a]", "network.q[1] must lie in (0, 1], got 'a'"),
    (
        "eval.networks=[{mode:fixed,p:[0.1,0.2],q:0.3}]",
        "eval.networks[0].p=[0.1, 0.2] is a list, but a test setting takes one p and one q",
    ),
    (
        "eval.networks=[{mode:fixed,p:0.1,q:0.3},{mode:fixed,p:0.1,q:[0.3,0.4,0.5]}]",
        "eval.networks[1].q=[0.3, 0.4, 0.5] is a list",
    ),
    # an unstable queue: the advice in the words of the command line
    (
        "eval.networks=[{mode:fixed,p:0.5,q:0.3}]",
        "eval.networks[0]={'mode': 'fixed', 'p': 0.5, 'q': 0.3}: the queue is unstable unless "
        "p < q (utilisation p/q < 1) or q = 1, got p=tensor([0.5000]), q=tensor([0.3000]); "
        "set allow_unstable: true in eval.networks[0] to simulate it anyway",
    ),
]


@pytest.mark.parametrize(("override", "message"), BAD, ids=[b[0] for b in BAD])
def test_bad_setting_is_refused_before_any_work_naming_it(tmp_path, monkeypatch, override, message):
    def no_work(*args, **kwargs):
        raise AssertionError("the job started working on a bad config")

    monkeypatch.setattr(jobs, "train", no_work)
    monkeypatch.setattr(jobs, "RunLock", no_work)
    with pytest.raises(ValueError, match=f"^{re.escape(message)}"):
        jobs.run(cfg_of(override), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_a_budget_without_a_single_update_is_refused():
    """train.num_envs=1 x train.episodes=2 x 100 slots = 200 frames < learning_starts=256:
    the LAA would stay the untrained, hold-like net."""
    with pytest.raises(ValueError, match="= 200 frames < train.learning_starts=256: no gradient"):
        validate_config(cfg_of("train.num_envs=1", "train.episodes=2"))
    validate_config(cfg_of("train.num_envs=1", "train.episodes=3"))  # 300 frames: updates


def test_no_updates_by_choice_is_a_warning_and_is_recorded(tmp_path, caplog):
    cfg = cfg_of("train.updates_per_step=0", "eval.baselines=[hold]", "eval.num_episodes=2")
    with caplog.at_level(logging.WARNING):
        metrics = jobs.run(cfg, tmp_path)
    assert "train.updates_per_step=0" in caplog.text
    assert metrics["train"]["updates"] == 0
    assert "no gradient update" in metrics["train"]["warnings"][0]


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_a_device_that_is_not_there_is_refused():
    with pytest.raises(ValueError, match="device='cuda': torch sees no CUDA device"):
        validate_config(cfg_of("device=cuda"))


@pytest.mark.parametrize(
    "experiment",
    sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml") if p.stem != "evaluate"),
)
@pytest.mark.parametrize("system", ["linear_vehicle", "cartpole"])
def test_every_experiment_passes(experiment, system):
    overrides = [f"+experiment={experiment}", f"system={system}"]
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        validate_config(compose(config_name="config", overrides=overrides))


@pytest.mark.parametrize(
    ("value", "ok"), [(3, True), (3.0, True), (True, False), ("3", False), (2.5, False), (0, False)]
)
def test_integer_accepts_integral_numbers_only(value, ok):
    if ok:
        assert integer("x", value, 1) == 3
    else:
        with pytest.raises(ValueError, match=rf"^x={re.escape(repr(value))} must be an integer"):
            integer("x", value, 1)


# --------------------------------------------------------------------------- flags
FALSE_SPELLINGS = ["no", "No", "NO", "off", "Off", "OFF", "false", "False", "FALSE"]


@pytest.mark.parametrize("spelling", FALSE_SPELLINGS)
def test_a_flag_written_as_yaml_false_is_false_everywhere(spelling):
    """``age.known_control=no`` ran with known controls and ``estimator.use_age=no`` fed the
    age (Python's truth of the string 'no'): each is now the run of ``=false``."""
    cfg = cfg_of(f"age.known_control={spelling}", f"estimator.use_age={spelling}")
    check_command_line(cfg, [])
    validate_config(cfg)
    reference = cfg_of("age.known_control=false", "estimator.use_age=false")
    assert cfg.age.known_control is False and cfg.estimator.use_age is False
    env = make_run_env(cfg, num_envs=1, seed=0)
    age_transform = next(t for t in env.transform if type(t).__name__ == "AgeTransform")
    assert age_transform.known_control is False
    assert baseline_names(cfg) == list(reference.system.baselines)  # not the known-control ones
    laa, expected = make_laa(cfg, 6, 4), make_laa(reference, 6, 4)
    assert (laa.use_age, laa.input_size) == (False, expected.input_size)


@pytest.mark.parametrize("spelling", ["yes", "Yes", "on", "ON", "true"])
def test_a_flag_written_as_yaml_true_is_true(spelling):
    cfg = cfg_of(f"age.known_control={spelling}", f"train.progress={spelling}")
    validate_config(cfg)
    assert cfg.age.known_control is True and cfg.train.progress is True


def test_every_flag_in_conf_is_checked():
    """Every setting of conf/ whose value is a bool is in validate.FLAGS (by its last name:
    the group files write their keys without the section); Hydra's own are Hydra's (the
    hydra/ group, and instantiate's ``_partial_`` of a ``_target_``)."""
    names = {name.rsplit(".", 1)[-1] for name in FLAGS}
    found = set()

    def walk(node):
        for key, value in node.items():
            if isinstance(value, dict) and key != "hydra":
                walk(value)
            elif isinstance(value, bool) and key != "_partial_":
                found.add(str(key))

    for path in (ROOT / "conf").rglob("*.yaml"):
        if "hydra" not in path.relative_to(ROOT / "conf").parts:
            walk(OmegaConf.to_container(OmegaConf.load(path)))
    assert found and found <= names, found - names


def test_make_env_reads_its_flags_as_yaml_does():
    """Before: AgeTransform(known_control="no") and NetworkTransform(check_finite="off")
    read the strings as true."""
    network = {"mode": "fixed", "p": 0.1, "q": 0.3, "check_finite": "off"}
    age = {"known_control": "no", "noisy_age": "No"}
    env = make_env({"name": "linear_vehicle"}, network, age, num_envs=1, seed=0)
    network_layer, age_layer = env.transform[0], env.transform[1]
    assert network_layer.check_finite is False and age_layer.known_control is False
    assert env.reset().get(keys.NOISY_AGE, None) is None  # noisy_age off: not written
    with pytest.raises(ValueError, match=r"^age\.known_control='maybe' must be true or false"):
        make_env({"name": "linear_vehicle"}, network, {"known_control": "maybe"}, seed=0)
    with pytest.raises(ValueError, match=r"^network\.diagnostics=1 must be true or false"):
        make_env({"name": "linear_vehicle"}, {**network, "diagnostics": 1}, age, seed=0)


# --------------------------------------------------------------------------- + keys
def _refused_before_work(monkeypatch, tmp_path, overrides):
    def no_work(*args, **kwargs):
        raise AssertionError("the job started working on a bad config")

    monkeypatch.setattr(jobs, "train", no_work)
    monkeypatch.setattr(jobs, "RunLock", no_work)
    with pytest.raises(ValueError) as err:
        jobs.run(cfg_of(*overrides), tmp_path / "run", overrides=overrides)
    assert not (tmp_path / "run").exists()
    return str(err.value)


NO_SUCH = "no setting {!r} in the config"
APPENDED = [
    ("+trian.lr=0.5", "+trian.lr=0.5: " + NO_SUCH.format("trian.lr"), "train.lr"),
    ("+train.lrr=0.5", "+train.lrr=0.5: " + NO_SUCH.format("train.lrr"), "train.lr"),
    ("++train.lrr=0.5", "++train.lrr=0.5: " + NO_SUCH.format("train.lrr"), "train.lr"),
    ("+estimator.hiden_size=3", "+estimator.hiden_size=3: ", "estimator.hidden_size"),
    ("+bogus=1", "+bogus=1: " + NO_SUCH.format("bogus") + " (every setting", None),
    ("+eval.bogus.x=1", "+eval.bogus.x=1: " + NO_SUCH.format("eval.bogus.x") + " (every", None),
    ("+age.bogus=1", "age={'known_control': False, 'noisy_age_model': 'per_packet', 'b", None),
    ("+network.alow_unstable=true", "network={'mode': 'fixed', 'p': 0.1, 'q'", "allow_unstable"),
]


@pytest.mark.parametrize(
    ("override", "message", "suggested"), APPENDED, ids=[a[0] for a in APPENDED]
)
def test_an_unknown_appended_key_is_refused_naming_the_closest(
    tmp_path, monkeypatch, override, message, suggested
):
    """Before: +trian.lr, +train.lrr, +bogus ... ran, the value ignored."""
    refused = _refused_before_work(monkeypatch, tmp_path, [override])
    assert refused.startswith(message), refused
    assert (
        (f"did you mean {suggested!r}?" in refused) if suggested else "did you mean" not in refused
    )


@pytest.mark.parametrize(
    "overrides",
    [
        ["+network.allow_unstable=false"],
        ["+network.diagnostics=true"],
        ["+age.noisy_age=true"],
        ["+system.env.init_pos_limit=5.0"],
        ["+experiment=fixed"],
        ["+pq=q05_p03"],
    ],
)
def test_an_appended_option_that_conf_leaves_out_is_accepted(overrides):
    cfg = cfg_of(*overrides)
    check_command_line(cfg, overrides)
    validate_config(cfg)


# --------------------------------------------------------------------------- p = q = 1
def test_p_equal_q_equal_one_is_a_stable_network_with_age_zero():
    """Every slot a packet, delivered in its own slot: the closed form gives 0 (its last
    term is 0/0 as written) and the simulated ages are 0 every slot."""
    assert average_age(1.0, 1.0) == 0.0
    assert average_age(torch.tensor([1.0, 0.5]), torch.tensor([1.0, 1.0])).tolist() == [0, 1]
    cfg = cfg_of("network.p=1", "network.q=1", "train.episode_len_mean_ages=8")
    validate_config(cfg)
    env = make_run_env(cfg, num_envs=4, seed=0)
    rollout = env.rollout(50, break_when_any_done=False)
    assert (rollout["next", keys.AGE] == 0).all()


def test_an_unstable_queue_is_simulated_with_the_flag_the_message_names():
    cfg = cfg_of("network.p=0.5", "+network.allow_unstable=true")
    validate_config(cfg)  # tiny: episodes as configured (train.episode_len_mean_ages=null)
    cfg = cfg_of("network.p=0.5", "+network.allow_unstable=true", "train.episode_len_mean_ages=8")
    with pytest.raises(ValueError, match=r"^network\.allow_unstable=true with p=0\.5, q=0\.3: an "):
        validate_config(cfg)


# --------------------------------------------------------------------------- per-env lists
def test_a_per_env_list_of_the_right_length_trains_and_is_tested_on_eval_networks():
    base = ["train.num_envs=2", "train.scaling_envs=2", "train.episodes=200"]
    lists = ["network.p=[0.1,0.2]", "network.q=[0.3,0.5]"]
    with pytest.raises(ValueError, match=r"^network\.p is a per-env list and eval\.networks=null"):
        validate_config(cfg_of(*base, *lists))
    validate_config(cfg_of(*base, *lists, "eval.networks=[{mode:fixed,p:0.1,q:0.3}]"))


def test_eval_baselines_takes_a_single_name():
    cfg = cfg_of("eval.baselines=hold")
    validate_config(cfg)
    assert baseline_names(cfg) == ["hold"]


# --------------------------------------------------------------------------- seed offsets
@pytest.mark.parametrize("offset", [0, SCALING_SEED_OFFSET, 1000])
def test_the_refused_seed_offsets_are_those_whose_episodes_training_runs(offset):
    """The test env is seeded ``seed + eval.seed_offset``; training's rounds use ``seed``
    and the scale warm-up ``seed + SCALING_SEED_OFFSET``: an offset is refused exactly when
    its first states are those of one of them."""
    cfg, seed, n = cfg_of(), 3, 4

    def starts(env_seed):
        return make_run_env(cfg, num_envs=n, seed=env_seed).reset()[keys.MEASUREMENT]

    test = starts(seed + offset)
    trained = [starts(seed), starts(seed + SCALING_SEED_OFFSET)]
    assert any(torch.equal(test, s) for s in trained) == (offset in colliding_seed_offsets())


# --------------------------------------------------------------------------- run directory
def test_an_unusable_run_directory_is_refused(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match=r"^hydra\.run\.dir='' is empty: the run would write"):
        check_output_dir("hydra.run.dir", "")
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=r"file is a file, not a directory$"):
        check_output_dir("hydra.run.dir", tmp_path / "file" / "run")
    assert check_output_dir("hydra.run.dir", tmp_path / "a" / "b") == tmp_path / "a" / "b"
    # a read-only directory (root writes through file modes: the answer of access(2) faked)
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: Path(p) != tmp_path and real_access(p, mode))
    with pytest.raises(ValueError, match=rf"{re.escape(str(tmp_path))} is not writable"):
        check_output_dir("hydra.run.dir", tmp_path / "run")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only mode directory")
def test_a_read_only_run_directory_is_refused(tmp_path):
    tmp_path.chmod(0o555)
    try:
        with pytest.raises(ValueError, match="is not writable"):
            check_output_dir("hydra.run.dir", tmp_path / "run")
    finally:
        tmp_path.chmod(0o755)


def test_a_bad_cartpole_parameter_names_itself():
    with pytest.raises(ValueError, match=r": gravity must be a finite number, got 'g'$"):
        validate_config(cfg_of("system=cartpole", "system.env.gravity=g"))


# --------------------------------------------------------------------------- TrainSettings
def test_train_settings_are_the_train_section_checked_once():
    """The section as typed values: flags as bools, 8.0 as 8, the snapshots a tuple; a
    variant by dataclasses.replace is checked again."""
    from dataclasses import replace

    from laa_rl.settings import TrainSettings

    cfg = cfg_of("train.progress=no", "train.num_envs=8.0", "train.snapshot_updates=[3,9]")
    settings = TrainSettings.from_config(cfg.train)
    assert settings.progress is False and settings.enabled is True
    assert settings.num_envs == 8 and type(settings.num_envs) is int
    assert settings.snapshot_updates == (3, 9)
    assert settings.rounds == -(-int(cfg.train.episodes) // 8)  # ceil(episodes / num_envs)
    assert TrainSettings.from_config(settings) is settings
    with pytest.raises(ValueError, match=r"^train.lr=0 must be a finite number > 0"):
        replace(settings, lr=0)


def test_train_settings_name_a_missing_or_unknown_setting():
    from laa_rl.settings import TrainSettings

    section = OmegaConf.to_container(cfg_of().train, resolve=True)
    missing = {k: v for k, v in section.items() if k != "lr_min"}
    with pytest.raises(ValueError, match=r"^train.lr_min is missing from the train section"):
        TrainSettings.from_config(missing)
    with pytest.raises(ValueError, match=r"^train.lrr is no train setting; did you mean 'lr'"):
        TrainSettings.from_config({**section, "lrr": 0.5})


# --------------------------------------------------------------------------- other sections
def test_eval_settings_are_the_eval_section_checked_once():
    """Typed values (8.0 is 8, the age keys and networks tuples of plain values, resolved
    in the whole config); the run's seed only words a colliding offset's error."""
    from dataclasses import replace

    from laa_rl.settings import EvalSettings, eval_settings

    cfg = cfg_of(
        "eval.num_episodes=8.0",
        "eval.networks=[{mode: fixed, p: 0.1, q: 0.3},{mode: varying}]",
        "eval.baselines=[hold]",
        "seed=5",
    )
    settings = eval_settings(cfg)
    assert settings.num_episodes == 8 and type(settings.num_episodes) is int
    assert settings.age_keys == ("age",) and settings.baselines == ["hold"]
    assert settings.networks == ({"mode": "fixed", "p": 0.1, "q": 0.3}, {"mode": "varying"})
    assert all(type(n) is dict for n in settings.networks)
    assert settings.noisy_age_model is None and settings.checkpoint is None
    assert settings.env_seed(cfg.seed) == 5 + int(cfg.eval.seed_offset)
    assert EvalSettings.from_config(settings) is settings
    with pytest.raises(ValueError, match=r"^eval.episode_len=0 must be an integer >= 1"):
        replace(settings, episode_len=0)
    with pytest.raises(
        ValueError, match=r"\(seed \+ eval.seed_offset = 7924\) would be those of the scale"
    ):
        EvalSettings.from_config({**OmegaConf.to_container(cfg.eval), "seed_offset": 7919}, seed=5)
    section = OmegaConf.to_container(cfg.eval, resolve=True)
    with pytest.raises(ValueError, match=r"^eval.age_keys is missing from the eval section"):
        EvalSettings.from_config({k: v for k, v in section.items() if k != "age_keys"})
    with pytest.raises(ValueError, match=r"^eval.num_episode is no eval setting; did you mean"):
        EvalSettings.from_config({**section, "num_episode": 3})
    with pytest.raises(ValueError, match=r"^eval.noisy_age_model='bogus' is not one of"):
        EvalSettings.from_config({**section, "noisy_age_model": "bogus"})


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({"loss_factor": 1}, "divergence.loss_factor=1 must be a number > 1 (a multiple of the "),
        ({"rmse_factor": True}, "divergence.rmse_factor=True must be a number > 1"),
        ({"rmse_factor": float("nan")}, "divergence.rmse_factor=nan must be a number > 1"),
        ({"loss_factr": 5}, "divergence.loss_factr is no divergence setting; did you mean"),
    ],
)
def test_divergence_settings_refuse_a_factor_out_of_range(section, message):
    from laa_rl.settings import DivergenceSettings

    with pytest.raises(ValueError, match=f"^{re.escape(message)}"):
        DivergenceSettings.from_config(section)


def test_divergence_and_logger_settings_read_their_sections():
    from laa_rl.settings import DivergenceSettings, LoggerSettings

    cfg = cfg_of("divergence.rmse_factor=null")
    divergence = DivergenceSettings.from_config(cfg.divergence)
    assert divergence.rmse_factor is None and divergence.loss_factor == 1.0e4
    assert DivergenceSettings.from_config(None) == DivergenceSettings(None, None)  # no section
    assert DivergenceSettings.from_config({"loss_factor": 50}).loss_factor == 50.0
    logger = LoggerSettings.from_config(cfg_of("logger.backend=csv").logger)
    assert logger.enabled and logger.project == "laa-rl"
    assert not LoggerSettings.from_config(cfg.logger).enabled  # TINY: none
    with pytest.raises(ValueError, match=r"^logger.backend='mlflow' is not one of"):
        LoggerSettings.from_config({"backend": "mlflow"})
    with pytest.raises(ValueError, match=r"^logger.projet is no logger setting; did you mean"):
        LoggerSettings.from_config({"backend": "csv", "projet": "x"})
