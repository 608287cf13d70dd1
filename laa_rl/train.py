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
  y^(t-1) alone. This is the default; it measured better than ``stored``, whose stored states
  come from older weights than the ones replaying them (see ``docs/training.md``).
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

import math
import random
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, SliceSampler
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import RandomPolicy, step_mdp
from tqdm.auto import tqdm

from laa_rl import keys
from laa_rl.checkpoint import (
    CHECKPOINT_NAME,
    apply_model,
    load_model,
    make_payload,
    resume_checkpoint,
    save_checkpoint,
)
from laa_rl.checks import check_choice
from laa_rl.estimators.laa import LAA
from laa_rl.losses import make_loss_fn
from laa_rl.rundir import trim_csv_logs

REPLAY_MODES = ("transition", "sequence")
REPLAY_STATES = ("stored", "zero")
RESUME_MODES = ("auto", True, False)
#: the scale warm-up's env seed is ``seed + SCALING_SEED_OFFSET`` (evaluation uses
#: ``seed + eval.seed_offset``, 1000 by default)
SCALING_SEED_OFFSET = 7919
SNAPSHOT_DIR = "snapshots"


class NonFiniteLossError(FloatingPointError):
    """Raised when a training loss is NaN or infinite; the last good checkpoint is kept."""


@dataclass
class Counters:
    """Progress counters saved with the checkpoint."""

    round: int = 0  # rounds completed
    frames: int = 0  # env frames (slots x envs) collected
    updates: int = 0  # gradient steps taken
    credit: float = 0.0  # fractional update credit carried between chunks
    segments: int = 0  # trajectory segments written (ids for the SliceSampler)


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    model: LAA
    counters: Counters
    checkpoint: Path | None
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0
    resumed: bool = False


# --------------------------------------------------------------------------- helpers
def _cfg_dict(cfg: Any) -> dict:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    return dict(cfg) if cfg is not None else {}


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch's global RNG (RandomPolicy draws from the latter)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (the global RNG is what we must seed)
    torch.manual_seed(seed)


_SKIP_ATTRS = ("_parent", "_container")  # back-references of torchrl transforms


def _find_generators(obj: Any, prefix: str = "env", seen: set | None = None) -> dict:
    """Every ``torch.Generator`` reachable from an env stack, by attribute path.

    Walks the attributes of laa_rl/torchrl objects and ``nn.Module`` children (not the
    transforms' back-references to their env), each object and generator once.
    """
    seen = set() if seen is None else seen
    if id(obj) in seen or not hasattr(obj, "__dict__"):
        return {}
    seen.add(id(obj))
    found: dict[str, torch.Generator] = {}
    for name, value in sorted(vars(obj).items()):
        path = f"{prefix}.{name}"
        if name in _SKIP_ATTRS or id(value) in seen:
            continue
        if isinstance(value, torch.Generator):
            seen.add(id(value))
            found[path] = value
        elif name == "_modules" and isinstance(value, dict):
            for k, v in value.items():
                found.update(_find_generators(v, f"{prefix}.{k}", seen))
        elif type(value).__module__.split(".")[0] in ("laa_rl", "torchrl"):
            found.update(_find_generators(value, path, seen))
    return found


def rng_state(env: EnvBase | None = None) -> dict:
    """RNG states of python, numpy, torch and every generator of ``env``."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),  # noqa: NPY002
        "torch": torch.get_rng_state(),
    }
    if env is not None:
        state["env"] = {k: g.get_state() for k, g in _find_generators(env).items()}
    return state


def set_rng_state(state: Mapping, env: EnvBase | None = None) -> None:
    """Restore what :func:`rng_state` saved."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    torch.set_rng_state(state["torch"])
    if env is not None:
        gens = _find_generators(env)
        saved = state.get("env", {})
        if set(gens) != set(saved):
            raise ValueError(
                f"checkpoint RNG streams {sorted(saved)} do not match this env's {sorted(gens)}"
            )
        for k, g in gens.items():
            g.set_state(saved[k])


# --------------------------------------------------------------------------- factories
def make_train_env(cfg: DictConfig, *, num_envs: int, seed: int) -> EnvBase:
    """The env stack of the config (``laa_rl.envs.make_env``), batched over ``num_envs``."""
    from laa_rl.envs import make_env

    system = {"name": cfg.system.name, **_cfg_dict(cfg.system.env)}
    return make_env(
        system,
        _cfg_dict(cfg.network),
        _cfg_dict(cfg.age),
        num_envs=num_envs,
        seed=seed,
        device=cfg.device,
    )


def system_dims(env: EnvBase) -> tuple[int, int]:
    """``(measurement_dim, target_dim)`` of the system under an env stack."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    return int(base.measurement_dim), int(base.target_dim)


def make_laa(cfg: DictConfig, measurement_dim: int, target_dim: int) -> LAA:
    """The LAA of ``cfg.estimator`` for a system with these dims.

    Every setting is read from the config as composed (``conf/estimator/*.yaml``,
    ``conf/system/*.yaml``, ``conf/train/*.yaml``: the defaults live there only); a missing
    key is an error. A checkpoint's stored config gets the settings added after it was
    written from :data:`laa_rl.evaluate.CHECKPOINT_BACKFILL`.
    """
    est = cfg.estimator
    replay_state = cfg.train["replay_state"]
    check_choice("train.replay_state", replay_state, REPLAY_STATES)
    replay = cfg.train["replay"]
    check_choice("train.replay", replay, REPLAY_MODES)
    return LAA(
        measurement_dim,
        target_dim,
        use_age=bool(est.use_age),
        age_key=str(est.age_key),
        hidden_size=int(est.hidden_size),
        parameterisation=str(est.parameterisation),
        feature_scale=_opt_list(est["feature_scale"]),
        delta_scale=_opt_list(est["delta_scale"]),
        angle_components=list(cfg.system["angle_components"]),
        invariant_components=list(cfg.system["invariant_components"]),
        age_transform=str(est.age_transform),
        age_scale=float(est.age_scale),
        carry_lstm_state=not (replay == "transition" and replay_state == "zero"),
        increment_scale=str(est["increment_scale"]),
    )


def _opt_list(value: Any) -> list[float] | None:
    return None if value is None else [float(v) for v in value]


def make_replay_buffer(tcfg: DictConfig | Mapping) -> TensorDictReplayBuffer:
    """``TensorDictReplayBuffer`` over ``LazyTensorStorage(buffer_size)``.

    Transition replay samples ``batch_size`` experiences uniformly; sequence replay samples
    ``batch_size // (seq_len - burn_in)`` slices of ``seq_len`` slots within one segment.
    """
    size = int(tcfg["buffer_size"])
    if size < 1:
        raise ValueError(f"train.buffer_size={size} must be >= 1")
    if tcfg["replay"] == "sequence":
        seq_len, burn_in = int(tcfg["seq_len"]), int(tcfg["burn_in"])
        if not 0 <= burn_in < seq_len <= int(tcfg["chunk_len"]):
            raise ValueError(
                f"need 0 <= train.burn_in ({burn_in}) < train.seq_len ({seq_len}) "
                f"<= train.chunk_len ({tcfg['chunk_len']})"
            )
        num_slices = max(1, int(tcfg["batch_size"]) // (seq_len - burn_in))
        sampler = SliceSampler(slice_len=seq_len, traj_key="traj", strict_length=True)
        batch = num_slices * seq_len
    else:
        sampler = RandomSampler()
        batch = int(tcfg["batch_size"])
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(size), sampler=sampler, batch_size=batch
    )


def make_optimizer(model: torch.nn.Module, tcfg: DictConfig | Mapping) -> torch.optim.Adam:
    """Adam with the paper's L2 weight decay (``torch.optim.Adam(weight_decay=...)``)."""
    return torch.optim.Adam(
        model.parameters(), lr=float(tcfg["lr"]), weight_decay=float(tcfg["weight_decay"])
    )


def scheduled_lr(tcfg: Mapping, update: int, total_updates: int) -> float:
    """Learning rate of gradient step ``update`` (0-based): ``constant`` (the paper) or
    ``cosine`` from ``lr`` down to ``lr_min`` over the planned ``total_updates``.

    A pure function of the step counter, so a resumed run follows the same schedule.
    """
    lr, schedule = float(tcfg["lr"]), tcfg.get("lr_schedule", "constant")
    if schedule == "constant":
        return lr
    if schedule != "cosine":
        raise ValueError(f"train.lr_schedule={schedule!r} is not one of ('constant', 'cosine')")
    lr_min = float(tcfg.get("lr_min", 0.0))
    frac = min(update / max(total_updates, 1), 1.0)
    return lr_min + (lr - lr_min) * 0.5 * (1.0 + math.cos(math.pi * frac))


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Set the learning rate of every parameter group."""
    for group in optimizer.param_groups:
        group["lr"] = lr


def make_logger(cfg: DictConfig, run_dir: Path):
    """A ``torchrl.record.loggers`` logger (``logger.backend``: csv, tensorboard, wandb, none)."""
    from torchrl.record.loggers import get_logger

    backend = cfg.logger.backend
    if backend in (None, "", "none"):
        return None
    kwargs = {}
    if backend == "wandb":
        kwargs["wandb_kwargs"] = {"project": cfg.logger.project, "dir": str(run_dir)}
    return get_logger(backend, logger_name=str(run_dir / "logs"), experiment_name="laa", **kwargs)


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


def episode_plan(tcfg: Mapping, network: Mapping) -> tuple[int, int]:
    """``(episode_len, rounds)`` of a run: ``train.episode_len`` and
    ``ceil(train.episodes / train.num_envs)`` rounds, unless episodes must be longer.

    A fixed network whose stationary mean age (:func:`laa_rl.network.average_age`) times
    ``train.episode_len_mean_ages`` exceeds ``episode_len`` (heavy load, p close to q: 233
    slots at p = 0.297, q = 0.3; 500-9900 at q = 0.007) would train only on the transient
    from the reset, never on the ages it is tested on. Its episodes are then made longer
    and fewer, keeping the batched slots (``rounds * episode_len``), hence the frames and the
    gradient updates, as planned: ``rounds`` becomes the largest count whose episodes are
    long enough (at least 1, so episodes reach at most ``rounds * episode_len`` slots).
    ``null`` keeps the plan as configured; a varying network keeps it too.
    """
    episode_len = int(tcfg["episode_len"])
    rounds = math.ceil(int(tcfg["episodes"]) / int(tcfg["num_envs"]))
    factor = tcfg["episode_len_mean_ages"]
    if factor is None or network.get("mode", "fixed") != "fixed":
        return episode_len, rounds
    from laa_rl.network import average_age

    needed = math.ceil(float(factor) * float(average_age(network["p"], network["q"])))
    if needed <= episode_len:
        return episode_len, rounds
    batched_slots = rounds * episode_len
    rounds = max(1, batched_slots // needed)
    return batched_slots // rounds, rounds


def _chunks(episode_len: int, chunk_len: int) -> Iterator[int]:
    done = 0
    while done < episode_len:
        step = min(chunk_len, episode_len - done)
        yield step
        done += step


def _validate_train_cfg(t: Mapping) -> None:
    names = ("num_envs", "episodes", "episode_len", "chunk_len", "batch_size", "scaling_envs")
    for name in names:
        if int(t[name]) < 1:
            raise ValueError(f"train.{name}={t[name]} must be >= 1")
    factor = t.get("episode_len_mean_ages")
    if factor is not None and not (math.isfinite(float(factor)) and float(factor) > 0):
        raise ValueError(f"train.episode_len_mean_ages={factor} must be > 0 (or null: off)")
    if int(t["scaling_warmup"]) < 2:
        raise ValueError(f"train.scaling_warmup={t['scaling_warmup']} must be >= 2 (slots)")
    if float(t["updates_per_step"]) < 0:
        raise ValueError(f"train.updates_per_step={t['updates_per_step']} must be >= 0")
    if t["resume"] not in RESUME_MODES:
        raise ValueError(f"train.resume={t['resume']!r} is not one of {RESUME_MODES}")
    norm = t.get("max_grad_norm")
    if norm is not None and not float(norm) > 0:
        raise ValueError(f"train.max_grad_norm={norm} must be > 0 (or null: no clipping)")


def train(cfg: DictConfig, run_dir: str | Path) -> TrainResult:
    """Train an LAA by Algorithm 1 (see the module docstring); returns the model and counters.

    Writes ``checkpoint.pt`` and the logs under ``run_dir``. Raises ``NonFiniteLossError``
    on a NaN/inf loss (the last good checkpoint stays), ``FileNotFoundError`` for a missing
    checkpoint that ``train.resume=true`` or ``train.init_from`` asks for, ``ValueError`` for a
    checkpoint of another system or input size.
    """
    tcfg = _cfg_dict(cfg.train)
    _validate_train_cfg(tcfg)
    max_grad_norm = tcfg.get("max_grad_norm")
    max_grad_norm = None if max_grad_norm is None else float(max_grad_norm)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / CHECKPOINT_NAME
    seed_everything(int(cfg.seed))
    n_envs = int(tcfg["num_envs"])
    episode_len, num_rounds = episode_plan(tcfg, _cfg_dict(cfg.network))

    # Create environment
    env = make_train_env(cfg, num_envs=n_envs, seed=int(cfg.seed))
    measurement_dim, target_dim = system_dims(env)

    # Create model
    laa = make_laa(cfg, measurement_dim, target_dim)
    env.append_transform(laa.make_tensordict_primer())
    policy = TensorDictSequential(laa, RandomPolicy(env.action_spec))

    # Create replay buffer
    buffer = make_replay_buffer(tcfg)
    loss_fn = make_loss_fn(laa, tcfg)
    with_state = tcfg["replay"] == "sequence" or tcfg["replay_state"] == "stored"

    # Create optimizer
    optimizer = make_optimizer(laa, tcfg)

    # Create logger
    logger = make_logger(cfg, run_dir)

    # Resume (or initialise)
    counters, resumed = Counters(), False
    resume = tcfg["resume"]
    found = resume_checkpoint(run_dir) if resume in ("auto", True) else None
    if resume is True and found is None:
        raise FileNotFoundError(f"train.resume=true but no checkpoint at {ckpt_path}")
    if found is not None:
        ckpt = found[1]
        apply_model(ckpt, found[0], cfg, laa)
        optimizer.load_state_dict(ckpt["optimizer"])
        for group in optimizer.param_groups:  # the config's hyperparameters win
            group.update(lr=float(tcfg["lr"]), weight_decay=float(tcfg["weight_decay"]))
        if ckpt.get("buffer") is not None:
            buffer.load_state_dict(ckpt["buffer"])
        counters = Counters(**ckpt["counters"])
        env.reset()  # builds the lazily created generators of the stack, then restore them
        set_rng_state(ckpt["rng"], env)
        resumed = True
        trim_csv_logs(run_dir / "logs", counters.frames)  # rows of the rounds to redo
        if counters.round >= num_rounds:
            logger = None  # finished already: a rerun logs nothing
    else:
        if tcfg.get("init_from"):
            load_model(tcfg["init_from"], cfg, laa)
        if not laa.scaling_fitted:
            laa.fit_scaling(scaling_rollout(cfg))

    # Main loop
    total_frames = num_rounds * n_envs * episode_len
    pbar = tqdm(
        total=total_frames,
        initial=counters.frames,
        unit="frame",
        disable=not tcfg["progress"],
        desc="train LAA",
    )
    learning_starts = max(int(tcfg["learning_starts"]), 1)
    total_updates = int(num_rounds * episode_len * float(tcfg["updates_per_step"]))
    losses: list[float] = []
    snapshots = sorted(int(u) for u in tcfg.get("snapshot_updates") or ())
    updates_at_round_start = counters.updates
    start = time.perf_counter()
    for _round in range(counters.round, num_rounds):
        td = env.reset()
        for steps in _chunks(episode_len, int(tcfg["chunk_len"])):
            with torch.no_grad():
                rollout = env.rollout(
                    steps, policy, tensordict=td, auto_reset=False, break_when_any_done=False
                )
            td = step_mdp(rollout[..., -1])
            buffer.extend(experiences(laa, rollout, counters.segments, with_state=with_state))
            counters.segments += n_envs
            counters.frames += n_envs * steps
            counters.credit += steps * float(tcfg["updates_per_step"])
            chunk_losses = []
            while counters.credit >= 1:
                counters.credit -= 1
                if len(buffer) < learning_starts:
                    continue
                loss = loss_fn(buffer.sample())
                if not torch.isfinite(loss):
                    pbar.close()
                    raise NonFiniteLossError(
                        f"non-finite loss {loss.item()} at update {counters.updates + 1} "
                        f"(round {counters.round}); stopped. Last good checkpoint kept: "
                        f"{ckpt_path if ckpt_path.is_file() else 'none written yet'}"
                    )
                set_lr(optimizer, scheduled_lr(tcfg, counters.updates, total_updates))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(laa.parameters(), max_grad_norm)
                optimizer.step()
                counters.updates += 1
                chunk_losses.append(loss.item())
            pbar.update(n_envs * steps)
            if chunk_losses:
                losses.append(float(np.mean(chunk_losses)))
                pbar.set_postfix(loss=f"{losses[-1]:.4g}")
                if logger is not None:
                    logger.log_metrics(
                        {
                            "train/loss": losses[-1],
                            "train/updates": counters.updates,
                            "train/buffer": len(buffer),
                        },
                        step=counters.frames,
                    )
        counters.round += 1
        every = int(tcfg["checkpoint_every"])
        if every > 0 and (counters.round % every == 0 or counters.round == num_rounds):
            rng, keep = rng_state(env), bool(tcfg["save_buffer"])
            payload = make_payload(cfg, laa, optimizer, buffer, counters, rng, save_buffer=keep)
            save_checkpoint(ckpt_path, payload)
        for milestone in snapshots:  # weights at planned update counts (learning curves)
            if updates_at_round_start < milestone <= counters.updates:
                save_snapshot(run_dir, cfg, laa, optimizer, counters)
                break
        updates_at_round_start = counters.updates
    pbar.close()
    seconds = time.perf_counter() - start
    if logger is not None:
        logger.log_metrics({"train/seconds": seconds}, step=counters.frames)
    return TrainResult(
        laa, counters, ckpt_path if ckpt_path.is_file() else None, losses, seconds, resumed
    )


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


def scaling_rollout(cfg: DictConfig) -> TensorDictBase:
    """The warm-up that fits the LAA's scales: ``train.scaling_envs`` episodes of
    ``train.scaling_warmup`` slots under the random controls, on its own env stack.

    Its size is its own, not the training run's (``num_envs`` is 1 in the paper preset), so
    every preset fits the same scales for a system and network; its seed (env and controls)
    is derived from the run's seed and kept apart from the training and evaluation streams.
    """
    envs, slots = int(cfg.train.scaling_envs), int(cfg.train.scaling_warmup)
    seed = int(cfg.seed) + SCALING_SEED_OFFSET
    env = make_train_env(cfg, num_envs=envs, seed=seed)
    # the random controls draw from torch's global RNG: a forked, seeded one keeps the
    # warm-up a function of the seed alone and leaves the training stream untouched
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(seed)
        return env.rollout(max(slots, 2), RandomPolicy(env.action_spec), break_when_any_done=False)
