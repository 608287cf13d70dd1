"""Training LAA by the paper's Algorithm 1, built from TorchRL parts.

The loop (:func:`train`) reads top to bottom::

    # Create environment   make_env(system, network, age) + the LAA's TensorDictPrimer
    # Create model         make_laa(cfg, env)            (scales fitted on a warm-up rollout)
    # Create replay buffer TensorDictReplayBuffer(LazyTensorStorage(buffer_size), sampler)
    # Create optimizer     Adam(lr=1e-4, weight_decay=1e-3)
    # Create logger        torchrl.record.loggers (CSV by default)
    # Resume               model, optimizer, buffer, RNG states and counters from checkpoint.pt
    # Main loop            per round: reset N envs; per chunk: env.rollout(chunk_len) with the
                           online LAA + RandomPolicy; store experiences; gradient steps

The parts live where one config gives them to training and evaluation alike: the factories in
:mod:`laa_rl.factories`, the episode plan and the scale warm-up in :mod:`laa_rl.episodes`,
the losses in :mod:`laa_rl.losses`, the RNG states in :mod:`laa_rl.rng`, the checkpoint
files in :mod:`laa_rl.storage.checkpoint`; their names are importable from here too.

Episodes, rounds, replay ratio
------------------------------
``num_envs = N`` episodes run side by side as one batched env; a *round* is one batch of N
episodes of ``episode_len`` slots, and training runs ``ceil(episodes / N)`` rounds. Within a
round, every ``chunk_len`` slots the ``N * chunk_len`` new experiences go to the buffer and
``updates_per_step * chunk_len`` gradient steps follow (fractional credit carried over), each
on a mini-batch of ``batch_size`` samples. The *replay ratio* (samples drawn per experience
stored) is therefore ``updates_per_step * batch_size / N``: 256 for the paper preset
(N = 1, chunk_len = 1, one update per slot), and ``updates_per_step * 256 / N`` in general.

Experience and recurrence (what a replayed sample's LSTM state is)
-----------------------------------------------------------------
An experience is the paper's ``{I(t), y(t)}``: ``prev`` = y^(t-1) (the online LAA's own previous
estimate, after the ``is_init`` restart), ``y_tilde`` = y~(t), ``age`` = Delta(t), ``target`` =
y(t)[:target_dim], plus ``is_init``, a segment id ``traj`` and, where the replay reads it
(``replay_state=stored`` or ``replay=sequence``), the detached LSTM state ``(h, c)`` the online
network entered slot t with (R2D2's stored state).

* ``replay=transition`` (Algorithm 1): single transitions. ``replay_state=stored``: the cell
  starts from the stored ``(h, c)``; at test the LSTM state is carried (consistent).
  ``replay_state=zero``: the cell starts from zeros, as a literal reading of Algorithm 1 (it
  stores only ``I(t)``); the LAA is then built with ``carry_lstm_state=False`` so the test
  also zeroes ``(h, c)`` each slot and train and test agree: the recurrence is the fed-back
  y^(t-1) alone. This is the default: ``stored`` replays states that older weights made,
  not the ones replaying them (the comparison: ``docs/training.md``).
* ``replay=sequence``: slices of ``seq_len`` consecutive slots of one episode
  (:class:`torchrl.data.replay_buffers.SliceSampler`), started from the stored (or zero)
  state and the stored y^(t0-1); the first ``burn_in`` slots only refresh the state, the rest
  carry the loss, and the estimate is fed back inside the slice (truncated BPTT through both
  the LSTM state and y^(t-1)). A mini-batch holds ``batch_size // (seq_len - burn_in)``
  slices, so about ``batch_size`` loss terms. At test the state is carried.

The loss is Algorithm 1's, squared residual ``||y(t) - y^(t)||^2`` summed over the target
components and averaged over the mini-batch, optionally age-balanced
(``train.loss_weighting``, :func:`laa_rl.losses.make_loss_reduction`).

Resume and determinism
----------------------
``checkpoint.pt`` is written (atomically) at the end of every ``checkpoint_every`` rounds:
model, optimizer, the replay buffer (``save_buffer=true``; else it restarts empty, documented,
and the resumed run then differs from an uninterrupted one), torch/numpy/python RNG states and
every ``torch.Generator`` of the env stack, and the counters (round, frames, updates, update
credit). Every round starts with a full reset, so a run restarted from a round boundary with
the same config replays exactly what an uninterrupted run does: same seed, same result on
CPU. A kill mid-round loses that round's progress only. ``resume=auto`` continues from the
run directory's checkpoint if there is one; ``true`` requires it; ``false`` starts afresh.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from laa_rl import keys
from laa_rl.episodes import chunk_lengths, episode_plan, scaling_rollout
from laa_rl.estimators.laa import LAA
from laa_rl.factories import (
    config_dict,
    make_laa,
    make_logger,
    make_optimizer,
    make_policy,
    make_replay_buffer,
    make_run_env,
    scheduled_lr,
    set_lr,
    system_dims,
)
from laa_rl.losses import make_loss_fn
from laa_rl.rng import rng_state, seed_everything, set_rng_state
from laa_rl.settings import DivergenceSettings, TrainSettings
from laa_rl.storage.checkpoint import (
    CHECKPOINT_NAME,
    apply_model,
    load_model,
    make_payload,
    resume_checkpoint,
    save_checkpoint,
)
from laa_rl.storage.rundir import trim_csv_logs

__all__ = [
    "DivergedError",
    "NonFiniteLossError",
    "Counters",
    "TrainResult",
    "train",
    "experiences",
    "snapshot_path",
    "save_snapshot",
]

SNAPSHOT_DIR = "snapshots"


class DivergedError(FloatingPointError):
    """A run whose training loss or evaluation error exploded (``divergence`` in
    ``conf/config.yaml``, docs/runs.md); the last good checkpoint is kept."""


class NonFiniteLossError(DivergedError):
    """Raised when a training loss is NaN or infinite; the last good checkpoint is kept."""


@dataclass
class Counters:
    """Progress counters saved with the checkpoint."""

    round: int = 0  # rounds completed
    frames: int = 0  # env frames (slots x envs) collected
    updates: int = 0  # gradient steps taken
    credit: float = 0.0  # fractional update credit carried between chunks
    segments: int = 0  # trajectory segments written (ids for the SliceSampler)
    first_loss: float | None = None  # the first update's loss: the divergence test's unit


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    model: LAA
    counters: Counters
    checkpoint: Path | None
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0
    resumed: bool = False


# --------------------------------------------------------------------------- experiences
def experiences(
    laa: LAA, rollout: TensorDictBase, first_segment: int, *, with_state: bool = True
) -> TensorDict:
    """The experiences of a ``[N, T]`` rollout, env-major (one segment id per env row).

    ``with_state=False`` leaves out the LSTM state ``(h, c)`` (128 floats a sample), which
    transition replay from zero state never reads.
    """
    prev, h, c = laa.effective_state(rollout)
    n, t = rollout.batch_size
    data = {
        "prev": prev,
        "y_tilde": rollout.get(keys.RECEIVED_MEASUREMENT).to(prev.dtype),
        "target": rollout.get(keys.MEASUREMENT)[..., : laa.target_dim].to(prev.dtype),
        "is_init": rollout.get(keys.IS_INIT),
        "traj": (first_segment + torch.arange(n)).unsqueeze(-1).expand(n, t).clone(),
    }
    if with_state:
        data["h"], data["c"] = h, c
    if laa.use_age:
        data["age"] = laa.age_input(rollout)
    # the true state-group age, which the age-balanced loss weights by (whatever the LAA reads)
    data["loss_age"] = rollout.get(keys.AGE)[..., :1].to(prev.dtype)
    return TensorDict(data, batch_size=[n, t]).reshape(-1)


def train(cfg: DictConfig, run_dir: str | Path) -> TrainResult:
    """Train an LAA by Algorithm 1 (see the module docstring); returns the model and counters.

    Writes ``checkpoint.pt`` and the logs under ``run_dir``. Raises ``NonFiniteLossError``
    on a NaN/inf loss and ``DivergedError`` on a loss above ``divergence.loss_factor`` x
    the first update's (the last good checkpoint stays), ``FileNotFoundError`` for a missing
    checkpoint that ``train.resume=true`` or ``train.init_from`` asks for, ``ValueError`` for a
    checkpoint of another system or input size.
    """
    run = _build_run(cfg, Path(run_dir))
    counters, resumed, seconds_before = _start(run)
    losses: list[float] = []
    start = time.perf_counter()
    with _progress_bar(run, counters) as pbar:
        for _round in range(counters.round, run.num_rounds):
            updates_at_round_start = counters.updates
            td = run.env.reset()  # every round: a full reset (resume replays from here)
            for steps in chunk_lengths(run.episode_len, run.train.chunk_len):
                td = _collect(run, td, steps, counters)
                chunk_losses = _update_burst(run, counters, steps)
                pbar.update(run.num_envs * steps)
                if chunk_losses:
                    losses.append(float(np.mean(chunk_losses)))
                    pbar.set_postfix(loss=f"{losses[-1]:.4g}")
                    _log_losses(run, counters, losses[-1])
            counters.round += 1
            _save_round(run, counters, seconds_before, start, updates_at_round_start)
    seconds = seconds_before + time.perf_counter() - start  # every segment of the training
    if run.logger is not None:
        run.logger.log_metrics({"train/seconds": seconds}, step=counters.frames)
    checkpoint = run.ckpt_path if run.ckpt_path.is_file() else None
    return TrainResult(run.laa, counters, checkpoint, losses, seconds, resumed)


# --------------------------------------------------------------------- the loop's steps
@dataclass
class _Run:
    """What one training run is made of: its settings, its plan and its built parts."""

    cfg: DictConfig
    train: TrainSettings
    run_dir: Path
    ckpt_path: Path
    num_envs: int
    episode_len: int
    num_rounds: int
    env: EnvBase
    laa: LAA
    policy: TensorDictSequential
    buffer: TensorDictReplayBuffer
    loss_fn: Callable[[TensorDictBase], torch.Tensor]
    optimizer: torch.optim.Optimizer
    logger: Any
    with_state: bool  # the experiences keep the LSTM state (sequence or stored replay)
    loss_factor: float | None  # divergence.loss_factor (conf/config.yaml); None: no test

    @property
    def total_updates(self) -> int:
        """The gradient steps the whole run plans (the lr schedule's horizon)."""
        return int(self.num_rounds * self.episode_len * self.train.updates_per_step)


def _build_run(cfg: DictConfig, run_dir: Path) -> _Run:
    """Check the ``train`` section, seed, plan the episodes and build the run's parts (env,
    LAA with its primer, policy, replay buffer, loss, optimizer, logger), in that order."""
    settings = TrainSettings.from_config(cfg.train)
    run_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(int(cfg.seed))
    num_envs = settings.num_envs
    episode_len, num_rounds = episode_plan(settings, config_dict(cfg.network))
    env = make_run_env(cfg, num_envs=num_envs, seed=int(cfg.seed))
    laa = make_laa(cfg, *system_dims(env))
    env.append_transform(laa.make_tensordict_primer())
    policy = TensorDictSequential(laa, make_policy(cfg.get("policy"), env))
    buffer = make_replay_buffer(settings)
    loss_fn = make_loss_fn(laa, settings)
    optimizer = make_optimizer(laa, settings)
    return _Run(
        cfg=cfg,
        train=settings,
        run_dir=run_dir,
        ckpt_path=run_dir / CHECKPOINT_NAME,
        num_envs=num_envs,
        episode_len=episode_len,
        num_rounds=num_rounds,
        env=env,
        laa=laa,
        policy=policy,
        buffer=buffer,
        loss_fn=loss_fn,
        optimizer=optimizer,
        logger=make_logger(cfg, run_dir),
        with_state=settings.keeps_lstm_state,
        loss_factor=DivergenceSettings.from_config(cfg.get("divergence")).loss_factor,
    )


def _start(run: _Run) -> tuple[Counters, bool, float]:
    """Resume from the run directory's checkpoint (``train.resume``), or initialise (the
    weights of ``train.init_from``, the scales' warm-up); returns the counters, whether the
    run resumed, and the seconds trained before."""
    resume = run.train.resume
    found = resume_checkpoint(run.run_dir) if resume in ("auto", True) else None
    if resume is True and found is None:
        raise FileNotFoundError(f"train.resume=true but no checkpoint at {run.ckpt_path}")
    if found is None:
        if run.train.init_from:
            load_model(run.train.init_from, run.cfg, run.laa)
        if not run.laa.scaling_fitted:
            run.laa.fit_scaling(scaling_rollout(run.cfg, run.train))
        return Counters(), False, 0.0
    counters = _restore(found, run)
    trim_csv_logs(run.run_dir / "logs", counters.frames)  # rows of the rounds to redo
    if counters.round >= run.num_rounds:
        run.logger = None  # finished already: a rerun logs nothing
    return counters, True, float(found[1].get("seconds", 0.0))


def _progress_bar(run: _Run, counters: Counters) -> tqdm:
    """The frames bar (``train.progress``), from the frames already collected."""
    return tqdm(
        total=run.num_rounds * run.num_envs * run.episode_len,
        initial=counters.frames,
        unit="frame",
        disable=not run.train.progress,
        desc="train LAA",
    )


def _collect(run: _Run, td: TensorDictBase, steps: int, counters: Counters) -> TensorDictBase:
    """Run the policy ``steps`` slots from ``td``, store the experiences; the next root."""
    with torch.no_grad():
        rollout = run.env.rollout(
            steps, run.policy, tensordict=td, auto_reset=False, break_when_any_done=False
        )
    run.buffer.extend(experiences(run.laa, rollout, counters.segments, with_state=run.with_state))
    counters.segments += run.num_envs
    counters.frames += run.num_envs * steps
    counters.credit += steps * run.train.updates_per_step
    return step_mdp(rollout[..., -1])


def _update_burst(run: _Run, counters: Counters, steps: int) -> list[float]:
    """The gradient steps the update credit allows after a chunk (none while the buffer
    holds fewer than ``learning_starts`` experiences); their losses."""
    learning_starts = max(run.train.learning_starts, 1)
    chunk_losses = []
    while counters.credit >= 1:
        counters.credit -= 1
        if len(run.buffer) < learning_starts:
            continue
        chunk_losses.append(_update(run, counters))
    return chunk_losses


def _update(run: _Run, counters: Counters) -> float:
    """One gradient step on a replayed mini-batch (scheduled lr, optional clipping); its
    loss, after the NaN and divergence checks."""
    loss = run.loss_fn(run.buffer.sample())
    if not torch.isfinite(loss):
        kept = run.ckpt_path if run.ckpt_path.is_file() else "none written yet"
        raise NonFiniteLossError(
            f"non-finite loss {loss.item()} at update {counters.updates + 1} "
            f"(round {counters.round}); stopped. Last good checkpoint kept: {kept}"
        )
    loss_value = loss.item()
    if counters.first_loss is None:
        counters.first_loss = loss_value
    elif _exploded(loss_value, run.loss_factor, counters.first_loss):
        raise _diverged(loss_value, run.loss_factor, counters, run.ckpt_path, run.train.lr)
    set_lr(run.optimizer, scheduled_lr(run.train, counters.updates, run.total_updates))
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if run.train.max_grad_norm is not None:
        torch.nn.utils.clip_grad_norm_(run.laa.parameters(), run.train.max_grad_norm)
    run.optimizer.step()
    counters.updates += 1
    return loss_value


def _log_losses(run: _Run, counters: Counters, loss: float) -> None:
    """The chunk's mean loss, the update count and the buffer size, at the frame count."""
    if run.logger is not None:
        metrics = {"train/loss": loss, "train/updates": counters.updates}
        run.logger.log_metrics({**metrics, "train/buffer": len(run.buffer)}, step=counters.frames)


def _save_round(
    run: _Run, counters: Counters, seconds_before: float, start: float, updates_before: int
) -> None:
    """After a round: the checkpoint (every ``checkpoint_every`` rounds and the last) and
    a snapshot of the weights if the round passed a ``snapshot_updates`` milestone."""
    every = run.train.checkpoint_every
    if every > 0 and (counters.round % every == 0 or counters.round == run.num_rounds):
        rng, keep = rng_state(run.env), run.train.save_buffer
        seconds = seconds_before + time.perf_counter() - start
        payload = make_payload(
            run.cfg, run.laa, run.optimizer, run.buffer, counters, rng,
            save_buffer=keep, seconds=seconds,
        )  # fmt: skip
        save_checkpoint(run.ckpt_path, payload)
    # weights at planned update counts (learning curves)
    for milestone in run.train.snapshot_updates:
        if updates_before < milestone <= counters.updates:
            save_snapshot(run.run_dir, run.cfg, run.laa, run.optimizer, counters)
            break


def _exploded(loss: float, factor: float | None, first_loss: float) -> bool:
    """Whether ``loss`` is above ``factor`` x the first update's (``factor=None``: never)."""
    return factor is not None and first_loss > 0 and loss > factor * first_loss


def _diverged(
    loss: float, factor: float, counters: Counters, ckpt_path: Path, lr: float
) -> DivergedError:
    """The error of a loss that exploded (``divergence.loss_factor``)."""
    kept = ckpt_path if ckpt_path.is_file() else "none written yet"
    return DivergedError(
        f"training diverged: loss {loss:.4g} at update {counters.updates + 1} (round "
        f"{counters.round}) is above divergence.loss_factor={factor:g} x the first update's "
        f"loss {counters.first_loss:.4g}; stopped. Last good checkpoint kept: {kept}. Lower "
        f"train.lr (now {lr}), or clip the gradients (train.max_grad_norm)"
    )


def _restore(found: tuple[Path, dict], run: _Run) -> Counters:
    """Load a checkpoint ``(path, payload)`` into ``run``'s parts; returns its counters.

    The model (checked against the run's config), the optimizer (with the run's ``lr`` and
    ``weight_decay``, which win over the stored ones), the replay buffer if it was saved, and
    the RNG states of the globals and of every generator of ``env``.
    """
    path, ckpt = found
    apply_model(ckpt, path, run.cfg, run.laa)
    run.optimizer.load_state_dict(ckpt["optimizer"])
    for group in run.optimizer.param_groups:  # the config's hyperparameters win
        group.update(lr=run.train.lr, weight_decay=run.train.weight_decay)
    if ckpt.get("buffer") is not None:
        run.buffer.load_state_dict(ckpt["buffer"])
    run.env.reset()  # builds the lazily created generators of the stack, then restore them
    set_rng_state(ckpt["rng"], run.env)
    return Counters(**ckpt["counters"])


def snapshot_path(run_dir: str | Path, updates: int) -> Path:
    """Where :func:`train` keeps the weights after ``updates`` gradient steps."""
    return Path(run_dir) / SNAPSHOT_DIR / f"updates_{updates:09d}.pt"


def save_snapshot(run_dir: Path, cfg: DictConfig, laa: LAA, optimizer, counters) -> Path:
    """A checkpoint without the replay buffer nor RNG states (loadable by
    ``+experiment=evaluate checkpoint=...``), at the end of the round in which one of
    ``train.snapshot_updates`` was passed."""
    path = snapshot_path(run_dir, counters.updates)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = make_payload(cfg, laa, optimizer, None, counters, {}, save_buffer=False)
    save_checkpoint(path, payload)
    return path
