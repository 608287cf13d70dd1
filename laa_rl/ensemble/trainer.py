"""K LAA runs trained as one: Algorithm 1 (:mod:`laa_rl.train`) with every step batched
over the models.

    results = train_ensemble([cfg_1, ..., cfg_K], [run_dir_1, ..., run_dir_K])

The configs may differ in ``network.p``, ``network.q`` and ``seed`` only
(:func:`check_batchable` says why not otherwise), and their episode plans
(:func:`laa_rl.episodes.episode_plan`, which the network's mean age can lengthen) must be
the same: the K runs then take their rounds, chunks and gradient steps in lockstep.

What is shared and what is each model's
---------------------------------------
* **Collection**, ``collect="shared"`` (the default): one env batch of ``K * N`` envs, env
  ``k * N + n`` on model k's network (per-env ``p``, ``q``), seeded from all the models'
  seeds (:func:`group_seed`), its random controls from one stream of that seed; the K
  online LAAs in one batched step (:class:`~laa_rl.ensemble.stacked.StackedOnlineLAA`).
  Model k's episodes are then not those of its lone run (other random streams, the same
  distribution). ``collect="separate"``: each model collects on its own env stack, built
  and seeded as its lone run's, with its own stream for the controls: model k's
  experiences, mini-batches and updates are then those of its lone run, to float rounding
  (the batched cell sums in another order).
* **Each model's own**: its parameters and fitted scales (its own warm-up rollout,
  :func:`laa_rl.episodes.scaling_rollout`, as a lone run), its row of the replay memory
  (:class:`~laa_rl.ensemble.replay.StackedReplay`), its Adam moments (one Adam over the
  stacked parameters: Adam is elementwise, so that is K Adams), its learning rate schedule
  (the same function of the same step count for all), its random stream for the
  mini-batches (seeded as a lone run's global stream), its counters, gradient-norm clip,
  logger, checkpoint and snapshots.
* **One update**: the K mini-batches' losses in one ``vmap`` of the LAA's loss
  (:mod:`laa_rl.losses`), one backward of their sum (the models share no parameter, so each
  gets its own gradient), one optimizer step.

A non-finite loss stops that model only: it is left out of every later update (its
gradient is masked to 0), keeps its last good checkpoint, and its result is the
:class:`~laa_rl.train.NonFiniteLossError` its lone run raises; the others go on.

Files: each model's run directory receives what its lone run writes there
(``checkpoint.pt``, ``checkpoint.prev.pt``, ``logs/``, ``snapshots/``): the checkpoint holds
that model's LAA ``state_dict``, Adam state, replay buffer, counters and RNG states, in the
lone format, so :func:`laa_rl.train.train` resumes it and ``+experiment=evaluate`` loads it.
The checkpoint's ``rng`` also holds an ``ensemble`` entry (the shared collection's stream),
which a lone run ignores. Resuming an ensemble resumes every model from its checkpoint at
the same round (a kill between two models' checkpoint writes leaves some one round ahead:
those resume from ``checkpoint.prev.pt``).

``TrainResult.seconds`` is the ensemble's wall time (each model's share is not separable).
"""

from __future__ import annotations

import random
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase
from torchrl.envs.utils import RandomPolicy, step_mdp
from tqdm.auto import tqdm

from laa_rl.checkpoint import (
    CHECKPOINT_NAME,
    PREVIOUS_NAME,
    CheckpointError,
    apply_model,
    load_checkpoint,
    make_payload,
    resume_checkpoint,
    save_checkpoint,
)
from laa_rl.ensemble.replay import StackedReplay, StateDictOf
from laa_rl.ensemble.stacked import StackedLAA, StackedOnlineLAA
from laa_rl.episodes import chunk_lengths, episode_plan, scaling_rollout
from laa_rl.estimators.laa import LAA
from laa_rl.factories import (
    config_dict,
    make_laa,
    make_logger,
    make_optimizer,
    make_train_env,
    scheduled_lr,
    set_lr,
    system_dims,
    validate_train_cfg,
)
from laa_rl.losses import make_loss_fn
from laa_rl.rng import rng_state, set_rng_state
from laa_rl.rundir import trim_csv_logs
from laa_rl.train import Counters, NonFiniteLossError, TrainResult, experiences, snapshot_path

COLLECT_MODES = ("shared", "separate")
#: the settings the models of one ensemble may differ in
MEMBER_SETTINGS = ("network.p", "network.q", "seed")


@dataclass
class Member:
    """One model of an ensemble: its config, directory, streams, counters and outcome."""

    cfg: DictConfig
    run_dir: Path
    laa: LAA
    generator: torch.Generator  # its torch stream (mini-batches; controls when separate)
    python_state: tuple
    numpy_state: tuple
    counters: Counters = field(default_factory=Counters)
    env: EnvBase | None = None  # its own env stack (collect="separate")
    logger: object = None
    losses: list[float] = field(default_factory=list)
    failure: BaseException | None = None
    resumed: bool = False

    @property
    def alive(self) -> bool:
        return self.failure is None


# --------------------------------------------------------------------------- grouping
def batch_key(cfg: DictConfig) -> tuple:
    """What must be equal for two jobs to train as one ensemble: the resolved config less
    ``network.p``, ``network.q``, ``seed``, ``eval`` and ``hydra``, plus the episode plan."""
    flat = config_dict(cfg)
    flat.pop("hydra", None)
    flat.pop("eval", None)
    flat.pop("seed", None)
    network = dict(flat.get("network", {}))
    network.pop("p", None)
    network.pop("q", None)
    flat["network"] = network
    plan = episode_plan(config_dict(cfg.train), config_dict(cfg.network))
    return (repr(sorted(_flatten(flat).items())), plan)


def unbatchable_reason(cfg: DictConfig) -> str | None:
    """Why a job cannot train in an ensemble (``None``: it can)."""
    if not cfg.train.enabled:
        return "it evaluates a checkpoint (train.enabled=false): nothing to train"
    if cfg.train.replay != "transition":
        return f"train.replay={cfg.train.replay!r}: the ensemble replays transitions only"
    if cfg.train.get("init_from"):
        return "train.init_from is set: it starts from its own checkpoint"
    return None


def check_batchable(cfgs: Sequence[DictConfig]) -> None:
    """``ValueError`` naming the first job that cannot join the first one's ensemble."""
    for i, cfg in enumerate(cfgs):
        reason = unbatchable_reason(cfg)
        if reason:
            raise ValueError(f"job {i} cannot train in an ensemble: {reason}")
        if batch_key(cfg) != batch_key(cfgs[0]):
            diff = _differences(cfgs[0], cfg)
            raise ValueError(
                f"job {i} differs from job 0 in more than {', '.join(MEMBER_SETTINGS)}: "
                f"{diff or 'its episode plan (the network mean age lengthens episodes)'}"
            )


def _differences(a: DictConfig, b: DictConfig) -> list[str]:
    fa, fb = _flatten(config_dict(a)), _flatten(config_dict(b))
    skip = set(MEMBER_SETTINGS)
    return sorted(
        k
        for k in fa.keys() | fb.keys()
        if fa.get(k) != fb.get(k) and k not in skip and not k.startswith(("hydra.", "eval."))
    )


def _flatten(value, prefix: str = "") -> dict:
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: repr(value)}


def group_seed(seeds: Sequence[int]) -> int:
    """The shared collection's seed: one 62-bit draw of ``numpy.random.SeedSequence(seeds)``."""
    state = np.random.SeedSequence([int(s) for s in seeds]).generate_state(1, dtype=np.uint64)
    return int(state[0] >> np.uint64(2))


# --------------------------------------------------------------------------- the loop
def train_ensemble(
    cfgs: Sequence[DictConfig],
    run_dirs: Sequence[str | Path],
    *,
    collect: str = "shared",
) -> list[TrainResult | BaseException]:
    """Train the K runs of ``cfgs`` in their ``run_dirs`` as one ensemble (module doc).

    Returns, per run, its :class:`~laa_rl.train.TrainResult` or the exception that stopped
    it (:class:`~laa_rl.train.NonFiniteLossError`). Raises ``ValueError`` before any work
    for configs that cannot batch or a bad ``collect``.
    """
    if collect not in COLLECT_MODES:
        raise ValueError(f"collect={collect!r} is not one of {COLLECT_MODES}")
    if len(cfgs) != len(run_dirs) or not cfgs:
        raise ValueError(f"need one run directory per config, got {len(cfgs)} and {len(run_dirs)}")
    check_batchable(cfgs)
    for cfg in cfgs:
        validate_train_cfg(config_dict(cfg.train))
    cfg0 = cfgs[0]
    tcfg = config_dict(cfg0.train)
    device = torch.device(str(cfg0.device))
    n_envs, k_models = int(tcfg["num_envs"]), len(cfgs)
    episode_len, num_rounds = episode_plan(tcfg, config_dict(cfg0.network))
    max_grad_norm = tcfg.get("max_grad_norm")
    with torch.random.fork_rng(devices=[]):
        saved_python, saved_numpy = random.getstate(), np.random.get_state()  # noqa: NPY002
        try:
            members, env, policy_stream = _build(cfgs, run_dirs, collect, n_envs)
            return _run(
                members,
                env,
                policy_stream,
                tcfg,
                collect,
                device,
                n_envs,
                episode_len,
                num_rounds,
                max_grad_norm,
                k_models,
            )
        finally:
            random.setstate(saved_python)
            np.random.set_state(saved_numpy)  # noqa: NPY002


def _build(cfgs, run_dirs, collect, n_envs):
    """The members (their LAAs initialised as their lone runs'), the collection env."""
    dims = None
    members = []
    seeds = [int(c.seed) for c in cfgs]
    for cfg, run_dir in zip(cfgs, run_dirs, strict=True):
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        random.seed(int(cfg.seed))
        np.random.seed(int(cfg.seed) % 2**32)  # noqa: NPY002
        torch.manual_seed(int(cfg.seed))
        env = (
            make_train_env(cfg, num_envs=n_envs, seed=int(cfg.seed))
            if collect == "separate"
            else None
        )
        if dims is None:
            probe = env or make_train_env(cfg, num_envs=1, seed=0)
            dims = system_dims(probe)
        laa = make_laa(cfg, *dims)
        if env is not None:
            env.append_transform(laa.make_tensordict_primer())
        generator = torch.Generator().manual_seed(0)
        generator.set_state(torch.get_rng_state())
        members.append(
            Member(
                cfg,
                run_dir,
                laa,
                generator,
                random.getstate(),
                np.random.get_state(),  # noqa: NPY002
                env=env,
            )
        )
    env, policy_stream = None, None
    if collect == "shared":
        seed = group_seed(seeds)
        shared = OmegaConf.create(config_dict(cfgs[0]))
        shared.network.p = [float(c.network.p) for c in cfgs for _ in range(n_envs)]
        shared.network.q = [float(c.network.q) for c in cfgs for _ in range(n_envs)]
        env = make_train_env(shared, num_envs=n_envs * len(cfgs), seed=seed)
        env.append_transform(members[0].laa.make_tensordict_primer())
        policy_stream = torch.Generator().manual_seed(seed)
    return members, env, policy_stream


def _run(
    members,
    env,
    policy_stream,
    tcfg,
    collect,
    device,
    n_envs,
    episode_len,
    num_rounds,
    max_grad_norm,
    k_models,
):
    resume = tcfg["resume"]
    found = _resume_points(members) if resume in ("auto", True) else [None] * k_models
    if resume is True and any(f is None for f in found):
        pairs = zip(members, found, strict=True)
        missing = [str(m.run_dir / CHECKPOINT_NAME) for m, f in pairs if f is None]
        raise FileNotFoundError(f"train.resume=true but no checkpoint at {', '.join(missing)}")
    if any(f is not None for f in found) and any(f is None for f in found):
        raise CheckpointError(
            "some runs of this ensemble have a checkpoint and others not: "
            + ", ".join(
                f"{m.run_dir}: {'yes' if f else 'no'}" for m, f in zip(members, found, strict=True)
            )
        )
    resumed = found[0] is not None
    if not resumed:
        for member in members:
            if not member.laa.scaling_fitted:
                member.laa.fit_scaling(scaling_rollout(member.cfg))
    stacked = StackedLAA([m.laa for m in members]).to(device)
    params = stacked.parameters_in_order()
    optimizer = make_optimizer(_Params(params), tcfg)
    replay = StackedReplay(k_models, int(tcfg["buffer_size"]), device)
    if resumed:
        _restore(found, members, stacked, optimizer, replay, env, policy_stream, tcfg)
    for member in members:
        member.logger = make_logger(member.cfg, member.run_dir)
        if resumed:
            trim_csv_logs(member.run_dir / "logs", member.counters.frames)
            if member.counters.round >= num_rounds:
                member.logger = None
    template_loss = make_loss_fn(stacked.template, tcfg)
    online = (
        TensorDictSequential(StackedOnlineLAA(stacked, n_envs), RandomPolicy(env.action_spec))
        if env is not None
        else None
    )
    with_state = tcfg["replay_state"] == "stored"
    counters0 = members[0].counters
    pbar = tqdm(
        total=num_rounds * n_envs * episode_len * k_models,
        initial=counters0.frames * k_models,
        unit="frame",
        disable=not tcfg["progress"],
        desc=f"train {k_models} LAAs",
    )
    learning_starts = max(int(tcfg["learning_starts"]), 1)
    updates_per_step = float(tcfg["updates_per_step"])
    total_updates = int(num_rounds * episode_len * updates_per_step)
    snapshots = sorted(int(u) for u in tcfg.get("snapshot_updates") or ())
    batch_size = int(tcfg["batch_size"])
    start = time.perf_counter()
    clock = _Clock(counters0)
    for _round in range(counters0.round, num_rounds):
        td = env.reset() if env is not None else [m.env.reset() for m in members]
        for steps in chunk_lengths(episode_len, int(tcfg["chunk_len"])):
            if collect == "shared":
                data, td = _collect_shared(
                    online,
                    env,
                    td,
                    steps,
                    policy_stream,
                    stacked,
                    with_state,
                    clock.segments,
                    k_models,
                    n_envs,
                )
            else:
                data, td = _collect_separate(
                    members, stacked, td, steps, with_state, clock.segments
                )
            replay.extend(data)
            clock.advance(n_envs, steps, updates_per_step)
            chunk_losses = []
            while clock.credit >= 1:
                clock.credit -= 1
                if len(replay) < learning_starts:
                    continue
                losses = _update(
                    members,
                    stacked,
                    params,
                    optimizer,
                    replay,
                    template_loss,
                    batch_size,
                    tcfg,
                    clock,
                    total_updates,
                    max_grad_norm,
                )
                chunk_losses.append(losses)
            pbar.update(n_envs * steps * k_models)
            _log_chunk(members, clock, chunk_losses, len(replay))
        clock.round += 1
        _end_round(
            members,
            stacked,
            optimizer,
            replay,
            env,
            policy_stream,
            tcfg,
            clock,
            num_rounds,
            snapshots,
        )
    pbar.close()
    seconds = time.perf_counter() - start
    results: list[TrainResult | BaseException] = []
    for k, member in enumerate(members):
        if member.failure is not None:
            results.append(member.failure)
            continue
        if member.logger is not None:
            member.logger.log_metrics({"train/seconds": seconds}, step=member.counters.frames)
        laa = stacked.to_laa(k, member.laa)
        ckpt = member.run_dir / CHECKPOINT_NAME
        results.append(
            TrainResult(
                laa,
                member.counters,
                ckpt if ckpt.is_file() else None,
                member.losses,
                seconds,
                resumed,
            )
        )
    return results


class _Params:
    """What ``make_optimizer`` reads: ``parameters()``."""

    def __init__(self, params):
        self._params = params

    def parameters(self):
        return iter(self._params)


class _Clock:
    """The counters the models share while they train in lockstep (copied to each alive
    member's :class:`~laa_rl.train.Counters`)."""

    def __init__(self, counters: Counters) -> None:
        self.round, self.frames, self.updates = counters.round, counters.frames, counters.updates
        self.credit, self.segments = counters.credit, counters.segments
        self.updates_at_round_start = counters.updates

    def advance(self, n_envs: int, steps: int, updates_per_step: float) -> None:
        self.segments += n_envs
        self.frames += n_envs * steps
        self.credit += steps * updates_per_step

    def to(self, counters: Counters) -> None:
        counters.round, counters.frames, counters.updates = self.round, self.frames, self.updates
        counters.credit, counters.segments = self.credit, self.segments


# --------------------------------------------------------------------------- collection
def _collect_shared(online, env, td, steps, policy_stream, stacked, with_state, segments, k, n):
    """One chunk on the shared env batch; experiences ``[K, N * steps]``."""
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.set_rng_state(policy_stream.get_state())
        rollout = env.rollout(
            steps, online, tensordict=td, auto_reset=False, break_when_any_done=False
        )
        policy_stream.set_state(torch.get_rng_state())
    data = experiences(stacked.template, rollout, segments, with_state=with_state)
    data = data.reshape(k, n * steps)
    data["traj"] = (segments + torch.arange(n)).repeat_interleave(steps).expand(k, -1).clone()
    return data, step_mdp(rollout[..., -1])


def _collect_separate(members, stacked, tds, steps, with_state, segments):
    """One chunk on each model's own env stack, its controls from its own stream."""
    parts, next_tds = [], []
    for k, (member, td) in enumerate(zip(members, tds, strict=True)):
        laa = stacked.to_laa(k, member.laa)
        policy = TensorDictSequential(laa, RandomPolicy(member.env.action_spec))
        with torch.no_grad(), torch.random.fork_rng(devices=[]):
            torch.set_rng_state(member.generator.get_state())
            rollout = member.env.rollout(
                steps, policy, tensordict=td, auto_reset=False, break_when_any_done=False
            )
            member.generator.set_state(torch.get_rng_state())
        parts.append(experiences(laa, rollout, segments, with_state=with_state))
        next_tds.append(step_mdp(rollout[..., -1]))
    return torch.stack(parts), next_tds


# --------------------------------------------------------------------------- updates
def _update(
    members,
    stacked,
    params,
    optimizer,
    replay,
    template_loss,
    batch_size,
    tcfg,
    clock,
    total_updates,
    max_grad_norm,
):
    """One batched gradient step of every alive model; returns the ``[K]`` losses."""
    cells = replay.sample_indices([m.generator for m in members], batch_size)
    losses = stacked.losses(lambda laa, b: template_loss(b), replay.gather(cells))
    finite = torch.isfinite(losses).tolist()
    for k, member in enumerate(members):
        if member.alive and not finite[k]:
            member.failure = NonFiniteLossError(
                f"non-finite loss {losses[k].item()} at update {clock.updates + 1} "
                f"(round {clock.round}); stopped. Last good checkpoint kept: "
                f"{_last_good(member)}"
            )
    alive = torch.tensor([m.alive for m in members], device=losses.device)
    set_lr(optimizer, scheduled_lr(tcfg, clock.updates, total_updates))
    optimizer.zero_grad(set_to_none=True)
    torch.where(alive, losses, torch.zeros_like(losses)).sum().backward()
    for p in params:  # weight_hh is off the graph with zero LSTM state: its gradient is 0
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        else:
            p.grad.masked_fill_(~alive.view(-1, *[1] * (p.dim() - 1)), 0.0)
    if max_grad_norm is not None:
        _clip_per_model(params, float(max_grad_norm))
    optimizer.step()
    clock.updates += 1
    return losses.detach()


def _clip_per_model(params, max_norm: float) -> None:
    """``clip_grad_norm_`` of each model's own gradient (the stacked grads' row k)."""
    norms = torch.stack([p.grad.flatten(1).pow(2).sum(1) for p in params]).sum(0).sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for p in params:
        p.grad.mul_(scale.view(-1, *[1] * (p.dim() - 1)))


def _last_good(member: Member) -> str:
    path = member.run_dir / CHECKPOINT_NAME
    return str(path) if path.is_file() else "none written yet"


def _log_chunk(members, clock, chunk_losses, buffer_len) -> None:
    means = torch.stack(chunk_losses).mean(0).tolist() if chunk_losses else None
    for k, member in enumerate(members):
        if not member.alive:
            continue
        clock.to(member.counters)
        if means is None:
            continue
        member.losses.append(float(means[k]))
        if member.logger is not None:
            member.logger.log_metrics(
                {
                    "train/loss": member.losses[-1],
                    "train/updates": clock.updates,
                    "train/buffer": buffer_len,
                },
                step=clock.frames,
            )


# --------------------------------------------------------------------------- checkpoints
def _end_round(
    members, stacked, optimizer, replay, env, policy_stream, tcfg, clock, num_rounds, snapshots
) -> None:
    every = int(tcfg["checkpoint_every"])
    write = every > 0 and (clock.round % every == 0 or clock.round == num_rounds)
    passed = any(clock.updates_at_round_start < u <= clock.updates for u in snapshots)
    for k, member in enumerate(members):
        if not member.alive:
            continue
        clock.to(member.counters)
        if not (write or passed):
            continue
        laa = stacked.to_laa(k, member.laa)
        opt = StateDictOf(_member_optimizer_state(optimizer, k))
        if write:
            keep = bool(tcfg["save_buffer"])
            buffer = StateDictOf(replay.member_state_dict(k, tcfg)) if keep else None
            rng = _member_rng(member, env, policy_stream)
            payload = make_payload(
                member.cfg, laa, opt, buffer, member.counters, rng, save_buffer=keep
            )
            save_checkpoint(member.run_dir / CHECKPOINT_NAME, payload)
        if passed:
            path = snapshot_path(member.run_dir, member.counters.updates)
            path.parent.mkdir(parents=True, exist_ok=True)
            payload = make_payload(
                member.cfg, laa, opt, None, member.counters, {}, save_buffer=False
            )
            save_checkpoint(path, payload)
    clock.updates_at_round_start = clock.updates


def _member_optimizer_state(optimizer: torch.optim.Optimizer, k: int) -> dict:
    """Model ``k``'s rows of the stacked Adam state, as a lone run's Adam ``state_dict``."""
    full = optimizer.state_dict()
    state = {
        i: {name: (v if name == "step" else v[k]).detach().clone().cpu() for name, v in s.items()}
        for i, s in full["state"].items()
    }
    return {"state": state, "param_groups": full["param_groups"]}


def _member_rng(member: Member, env, policy_stream) -> dict:
    """The ``rng`` entry of model k's checkpoint: its streams as a lone run's globals."""
    rng = rng_state(member.env if member.env is not None else env)
    rng["python"], rng["numpy"] = member.python_state, member.numpy_state
    rng["torch"] = member.generator.get_state()
    if policy_stream is not None:
        rng["ensemble"] = {"controls": policy_stream.get_state()}
    return rng


def _resume_points(members) -> list:
    """Each model's ``(path, checkpoint)`` at one common round (``None``: none at all)."""
    found = [resume_checkpoint(m.run_dir) for m in members]
    rounds = [f[1]["counters"]["round"] for f in found if f is not None]
    if not rounds or len(set(rounds)) == 1:
        return found
    target = min(rounds)
    aligned = []
    for member, point in zip(members, found, strict=True):
        if point is not None and point[1]["counters"]["round"] != target:
            previous = member.run_dir / PREVIOUS_NAME
            ckpt = load_checkpoint(previous) if previous.is_file() else None
            if ckpt is None or ckpt["counters"]["round"] != target:
                raise CheckpointError(
                    "the runs of this ensemble stopped at different rounds "
                    f"({sorted(set(rounds))}) and {member.run_dir} keeps no checkpoint of "
                    f"round {target}: train them alone"
                )
            point = (previous, ckpt)
        aligned.append(point)
    return aligned


def _restore(found, members, stacked, optimizer, replay, env, policy_stream, tcfg) -> None:
    """Load every model's checkpoint into its slot (model, Adam rows, buffer row, streams)."""
    opt_state = optimizer.state_dict()
    stacked_state: dict[int, dict[str, list]] = {}
    for k, ((path, ckpt), member) in enumerate(zip(found, members, strict=True)):
        apply_model(ckpt, path, member.cfg, member.laa)
        stacked.load_member(k, member.laa.state_dict())
        for i, s in ckpt["optimizer"]["state"].items():
            for name, v in s.items():
                stacked_state.setdefault(int(i), {}).setdefault(name, []).append(v)
        if ckpt.get("buffer") is not None:
            replay.load_member(k, ckpt["buffer"], tcfg)
        rng = ckpt["rng"]
        member.python_state, member.numpy_state = rng["python"], rng["numpy"]
        member.generator.set_state(rng["torch"])
        member.counters = Counters(**ckpt["counters"])
        member.resumed = True
        if member.env is not None:
            member.env.reset()
            set_rng_state(rng, member.env)
    if env is not None:
        env.reset()  # builds the lazily created generators, then restore them
        set_rng_state(found[0][1]["rng"], env)
        controls = found[0][1]["rng"].get("ensemble", {}).get("controls")
        if controls is not None:
            policy_stream.set_state(controls)
    device = stacked.template.feature_scale.device
    state = {}
    for i, entries in stacked_state.items():
        state[i] = {
            name: (values[0] if name == "step" else torch.stack(values).to(device))
            for name, values in entries.items()
        }
    optimizer.load_state_dict({"state": state, "param_groups": opt_state["param_groups"]})
    for group in optimizer.param_groups:
        group.update(lr=float(tcfg["lr"]), weight_decay=float(tcfg["weight_decay"]))
