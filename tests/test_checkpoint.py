"""Checkpoint files: the previous good file is kept, a truncated or foreign file is an error
naming it, a resume falls back to the previous checkpoint and equals an uninterrupted run."""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from hydra import compose, initialize_config_dir

import laa_rl.storage.rundir as rundir
import laa_rl.train as train_mod
from laa_rl.factories import make_laa
from laa_rl.storage.checkpoint import (
    CHECKPOINT_NAME,
    PARTIAL_NAME,
    PREVIOUS_NAME,
    CheckpointError,
    CheckpointWriteError,
    apply_model,
    load_checkpoint,
    resume_checkpoint,
    save_checkpoint,
)
from laa_rl.storage.rundir import RunLock
from laa_rl.train import train

CONF = str(Path(__file__).resolve().parents[1] / "conf")
# two rounds of 8 episodes x 50 slots: a checkpoint after each, so checkpoint.prev.pt exists
TINY = ["train=tiny", "eval=tiny", "logger.backend=none", "train.progress=false"]
TINY += ["train.episode_len=50", "train.episode_len_mean_ages=null", "train.scaling_warmup=20"]


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, *overrides])


def fake(tag: int) -> dict:
    return {"signature": {"tag": tag}, "model": {"w": torch.full((3,), float(tag))}}


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished two-round run directory (checkpoint.pt: round 2, checkpoint.prev.pt: 1)."""
    run = tmp_path_factory.mktemp("trained")
    train(cfg_of(), run)
    return run


def test_save_keeps_the_previous_checkpoint_and_leaves_no_partial_file(tmp_path):
    path = tmp_path / CHECKPOINT_NAME
    save_checkpoint(path, fake(1))
    assert not (tmp_path / PREVIOUS_NAME).exists()
    save_checkpoint(path, fake(2))
    assert load_checkpoint(path)["signature"] == {"tag": 2}
    assert load_checkpoint(tmp_path / PREVIOUS_NAME)["signature"] == {"tag": 1}
    assert not (tmp_path / PARTIAL_NAME).exists()


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (lambda good: good[:1000], "cannot read checkpoint .*x.pt .*truncated"),
        (lambda good: b"hello\n", "cannot read checkpoint .*x.pt .*not a checkpoint"),
    ],
    ids=["truncated", "foreign"],
)
def test_truncated_or_foreign_file_is_an_error_naming_it(trained, tmp_path, content, match):
    bad = tmp_path / "x.pt"
    bad.write_bytes(content((trained / CHECKPOINT_NAME).read_bytes()))
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(bad)


def test_a_torch_file_that_is_not_a_checkpoint_is_named(tmp_path):
    other = tmp_path / "weights.pt"
    torch.save({"fc.weight": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match=r"weights.pt is not an laa-rl checkpoint.*fc.weight"):
        load_checkpoint(other)


def test_a_run_directory_stands_for_its_checkpoint(trained, tmp_path):
    inside = load_checkpoint(trained / CHECKPOINT_NAME)
    assert load_checkpoint(trained)["counters"] == inside["counters"]
    torch.save({}, tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match=r"directory without checkpoint.pt .*other.pt"):
        load_checkpoint(tmp_path)


def test_resume_falls_back_to_the_previous_checkpoint_and_cleans_a_partial_write(
    trained, tmp_path, caplog
):
    run = tmp_path / "run"
    run.mkdir()
    good = (trained / CHECKPOINT_NAME).read_bytes()
    (run / CHECKPOINT_NAME).write_bytes(good[: len(good) // 2])
    (run / PREVIOUS_NAME).write_bytes((trained / PREVIOUS_NAME).read_bytes())
    (run / PARTIAL_NAME).write_bytes(b"cut short")
    with caplog.at_level(logging.WARNING, logger="laa_rl.storage.checkpoint"):
        path, ckpt = resume_checkpoint(run)
    assert path == run / PREVIOUS_NAME and ckpt["counters"]["round"] == 1
    assert not (run / PARTIAL_NAME).exists()
    assert "resuming from the previous checkpoint" in caplog.text
    assert "checkpoint.tmp" in caplog.text


def test_no_readable_checkpoint_says_what_to_do(tmp_path):
    (tmp_path / CHECKPOINT_NAME).write_bytes(b"x")
    (tmp_path / PREVIOUS_NAME).write_bytes(b"y")
    with pytest.raises(CheckpointError, match="no readable checkpoint .*train.resume=false"):
        resume_checkpoint(tmp_path)
    assert resume_checkpoint(tmp_path / "empty") is None


def test_resume_from_the_previous_checkpoint_equals_the_uninterrupted_run(trained, tmp_path):
    """checkpoint.pt truncated after round 2: the rerun redoes round 2 from
    checkpoint.prev.pt and ends bit-identical to the uninterrupted run."""
    run = tmp_path / "run"
    run.mkdir()
    good = (trained / CHECKPOINT_NAME).read_bytes()
    (run / CHECKPOINT_NAME).write_bytes(good[:1000])
    (run / PREVIOUS_NAME).write_bytes((trained / PREVIOUS_NAME).read_bytes())
    resumed = train(cfg_of(), run)
    assert resumed.resumed
    straight = load_checkpoint(trained)
    assert vars(resumed.counters) == straight["counters"]
    for name, value in straight["model"].items():
        assert torch.equal(resumed.model.state_dict()[name], value), name
    assert load_checkpoint(run)["counters"]["round"] == 2  # the good one is written back


def test_checkpoint_of_another_system_is_a_clear_error(trained):
    cfg = cfg_of("system=cartpole")
    with pytest.raises(CheckpointError, match="system: checkpoint 'linear_vehicle' vs this run"):
        apply_model(load_checkpoint(trained), trained, cfg, make_laa(cfg, 4, 3))


def test_weights_that_do_not_fit_are_a_clear_error(trained):
    cfg = cfg_of()
    ckpt = load_checkpoint(trained)
    del ckpt["model"]["net.fc2.weight"]
    with pytest.raises(CheckpointError, match="weights in .* do not fit this LAA .*fc2.weight"):
        apply_model(ckpt, trained, cfg, make_laa(cfg, 6, 4))


def test_a_full_disk_leaves_no_partial_file_and_says_so(tmp_path, monkeypatch):
    """The write dies with ENOSPC after 64 KiB: checkpoint.tmp is removed at once (its space
    is free for the rerun's run.lock), the error says so in words, the previous file stays."""
    path = tmp_path / CHECKPOINT_NAME
    save_checkpoint(path, fake(1))

    def full_disk(obj, file):
        with open(file, "wb") if isinstance(file, (str, Path)) else file as out:
            out.write(b"x" * 65536)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(CheckpointWriteError, match="no space left on device: checkpoint") as err:
        save_checkpoint(path, fake(2))
    monkeypatch.undo()
    assert err.value.errno == errno.ENOSPC
    assert "0.1 MiB" in str(err.value) and "rerun the same command to resume" in str(err.value)
    assert not (tmp_path / PARTIAL_NAME).exists()
    assert load_checkpoint(path)["signature"] == {"tag": 1}
    with RunLock(tmp_path):  # the rerun takes the directory
        pass


def test_train_seconds_count_every_segment_of_a_resumed_run(tmp_path, monkeypatch):
    """A clock that moves 1 s per collected chunk (2 chunks a round): one round, then a
    second in a rerun, takes 2 + 2 s, as the two rounds straight do."""
    now = [0.0]
    real_step_mdp = train_mod.step_mdp

    def one_second_a_chunk(td):
        now[0] += 1.0
        return real_step_mdp(td)

    monkeypatch.setattr(train_mod, "time", SimpleNamespace(perf_counter=lambda: now[0]))
    monkeypatch.setattr(train_mod, "step_mdp", one_second_a_chunk)
    first = train(cfg_of("train.episodes=8"), tmp_path / "run")
    assert first.seconds == 2.0
    rerun = train(cfg_of("train.episodes=16"), tmp_path / "run")
    assert rerun.resumed and rerun.counters.round == 2
    assert rerun.seconds == 4.0 == train(cfg_of("train.episodes=16"), tmp_path / "straight").seconds
    assert load_checkpoint(tmp_path / "run")["seconds"] == 4.0


def test_a_full_disk_when_taking_the_lock_says_so_and_holds_nothing(tmp_path, monkeypatch):
    def full_disk(fd, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with monkeypatch.context() as patch:
        patch.setattr(rundir.os, "write", full_disk)
        with pytest.raises(OSError, match="no space left on device: cannot write .*run.lock"):
            RunLock(tmp_path).acquire()
    with RunLock(tmp_path):  # nothing held: the rerun takes it
        pass
