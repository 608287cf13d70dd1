"""K LAA runs trained as one: Algorithm 1 (:mod:`laa_rl.train`) with every step batched
over the models.

    results = train_ensemble([cfg_1, ..., cfg_K], [run_dir_1, ..., run_dir_K])

The configs may differ in ``network.p``, ``network.q`` and ``seed`` only
(:func:`check_batchable` says why not otherwise; ``train.replay=transition``). Their
episode plans (:func:`laa_rl.episodes.episode_plan`, which the network's mean age can
lengthen) must give the same total slots and either the same episode length or lengths
that ``train.chunk_len`` divides (:class:`Plan`): the K runs then take their chunks and
gradient steps in lockstep, each model's envs starting their episodes on its own
boundaries (a partial reset of the shared env batch).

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
* **Each model's own**: its parameters and fitted scales (fitted on its own warm-up
  episodes: with ``collect="separate"`` its lone run's,
  :func:`laa_rl.episodes.scaling_rollout`; with ``shared``, its envs of one warm-up batched
  over the models, :func:`shared_scaling`), its row of the replay memory
  (:class:`~laa_rl.ensemble.replay.StackedReplay`), its Adam moments (one Adam over the
  stacked parameters: Adam is elementwise, so that is K Adams; fused, :func:`fuse_optimizer`),
  its learning rate schedule
  (the same function of the same step count for all), its random stream for the
  mini-batches (seeded as a lone run's global stream), its counters, gradient-norm clip,
  logger, checkpoint and snapshots.
* **One update**: the K mini-batches' losses in one call of the LAA's own step over the
  stacked parameters, a ``baddbmm`` a layer: the lone run's
  :func:`~laa_rl.losses.transition_loss`, each model's reduced over its own samples
  (:mod:`laa_rl.ensemble.stacked_loss`), one
  backward of their sum (the models share no parameter, so each gets its own gradient),
  one optimizer step.

A non-finite loss stops that model only: it is left out of every later update (its
gradient is masked to 0), keeps its last good checkpoint, and its result is the
:class:`~laa_rl.train.NonFiniteLossError` its lone run raises; the others go on.

Files: each model's run directory receives what its lone run writes there
(``checkpoint.pt``, ``checkpoint.prev.pt``, ``logs/``, ``snapshots/``): the checkpoint holds
that model's LAA ``state_dict``, Adam state, replay buffer, counters and RNG states, in the
lone format, so :func:`laa_rl.train.train` resumes it and ``+experiment=evaluate`` loads it.
The checkpoint's ``rng`` also holds an ``ensemble`` entry (the shared collection's stream),
which a lone run ignores. Checkpoints are written at the slots where every model ends a
round (*sync points*: every round when the plans agree), for each model as its
``train.checkpoint_every`` asks. Resuming an ensemble resumes every model from its
checkpoint at the same sync point (a kill between two models' checkpoint writes leaves
some one sync point ahead: those resume from ``checkpoint.prev.pt``).

Device: ``device=cuda`` puts the env batch, the replay memory, the stacked models and the
update on the GPU (float32); the mini-batch indices are drawn on the CPU (each model's
stream) and moved, and the random controls then draw from CUDA's generator.

``TrainResult.seconds`` is the ensemble's wall time (each model's share is not separable).
"""

from __future__ import annotations

import random
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from laa_rl import keys
from laa_rl.ensemble.checkpoints import (
    lone_optimizer_flags,
    member_optimizer_state,
    member_rng,
    restore,
    resume_points,
)
from laa_rl.ensemble.grouping import (
    COLLECT_MODES,
    Plan,
    check_batchable,
    group_seed,
    make_plan,
)
from laa_rl.ensemble.replay import StackedReplay, StateDictOf
from laa_rl.ensemble.stacked import StackedLAA, StackedOnlineLAA
from laa_rl.ensemble.stacked_loss import make_stacked_loss
from laa_rl.ensemble.steps import collect_separate, collect_shared, log_chunk, update
from laa_rl.episodes import scaling_rollout
from laa_rl.estimators.laa import LAA
from laa_rl.factories import (
    config_dict,
    make_laa,
    make_logger,
    make_optimizer,
    make_policy,
    make_run_env,
    system_dims,
)
from laa_rl.settings import SCALING_SEED_OFFSET, DivergenceSettings, TrainSettings
from laa_rl.storage.checkpoint import (
    CHECKPOINT_NAME,
    CheckpointError,
    make_payload,
    save_checkpoint,
)
from laa_rl.storage.rundir import trim_csv_logs
from laa_rl.train import (
    Counters,
    TrainResult,
    snapshot_path,
)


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
    updates_at_round_start: int = 0  # for the snapshots of the round

    @property
    def alive(self) -> bool:
        return self.failure is None

    @cached_property
    def loss_factor(self) -> float | None:
        """Its config's ``divergence.loss_factor`` (``DivergenceSettings``), read once."""
        return DivergenceSettings.from_config(self.cfg.get("divergence")).loss_factor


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
    settings = [TrainSettings.from_config(cfg.train) for cfg in cfgs]  # each checks itself
    train = settings[0]  # check_batchable made them equal
    plan = make_plan(cfgs)
    with torch.random.fork_rng(devices=[]):
        saved_python, saved_numpy = random.getstate(), np.random.get_state()  # noqa: NPY002
        try:
            device = torch.device(str(cfgs[0].device))
            members, env, policy_stream = _build(cfgs, run_dirs, collect, train.num_envs)
            for member in members:
                member.laa.to(device)
            loop = _Loop(members, env, policy_stream, train, plan, device)
            return loop.run()
        finally:
            random.setstate(saved_python)
            np.random.set_state(saved_numpy)  # noqa: NPY002


def _build(cfgs, run_dirs, collect, n_envs):
    """The members (their LAAs initialised as their lone runs'), the collection env."""
    dims = None
    members = []
    for cfg, run_dir in zip(cfgs, run_dirs, strict=True):
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        random.seed(int(cfg.seed))  # the globals as a lone run seeds them
        np.random.seed(int(cfg.seed) % 2**32)  # noqa: NPY002
        torch.manual_seed(int(cfg.seed))
        env = None
        if collect == "separate":
            env = make_run_env(cfg, num_envs=n_envs, seed=int(cfg.seed))
        if dims is None:
            dims = system_dims(env or make_run_env(cfg, num_envs=1, seed=0))
        laa = make_laa(cfg, *dims)
        if env is not None:
            env.append_transform(laa.make_tensordict_primer())
        generator = torch.Generator().manual_seed(0)
        generator.set_state(torch.get_rng_state())  # the lone run's global stream from here
        python_state, numpy_state = random.getstate(), np.random.get_state()  # noqa: NPY002
        members.append(Member(cfg, run_dir, laa, generator, python_state, numpy_state, env=env))
    if collect == "separate":
        return members, None, None
    seed = group_seed([int(c.seed) for c in cfgs])
    env = shared_env(cfgs, n_envs, seed)
    env.append_transform(members[0].laa.make_tensordict_primer())
    return members, env, torch.Generator().manual_seed(seed)


#: the most env-slots one piece of the shared warm-up records (its memory grows with them:
#: ~300 bytes each); a longer warm-up runs on in pieces of fewer slots
WARMUP_ENV_SLOTS = 1024 * 1000


def shared_scaling(members: Sequence[Member]) -> None:
    """Fit every model's scales on one warm-up batched over the models: each model's
    ``train.scaling_envs`` envs on its own network, ``train.scaling_warmup`` slots, as
    :func:`laa_rl.episodes.scaling_rollout` (random controls), seeded from the models'
    seeds (the same distribution as a lone run's warm-up, other draws). One env batch for
    all the models, since a slot's cost is mostly fixed (one batch of 18 x 256 envs takes
    half the time of five of 1024); its slots run in pieces of at most
    :data:`WARMUP_ENV_SLOTS` env-slots, the same episodes as one rollout, of which only
    what the fit reads is kept."""
    cfg0 = members[0].cfg
    train = TrainSettings.from_config(cfg0.train)
    envs, slots = train.scaling_envs, max(train.scaling_warmup, 2)
    unfitted = [m for m in members if not m.laa.scaling_fitted]  # as a lone run: given scales
    if not unfitted:
        return
    seed = group_seed([int(m.cfg.seed) for m in unfitted]) + SCALING_SEED_OFFSET
    env = shared_env([m.cfg for m in unfitted], envs, seed)
    read = {m.laa.measurement_key for m in unfitted} | {keys.MEASUREMENT, keys.AGE}
    piece = max(1, WARMUP_ENV_SLOTS // env.batch_size[0])
    parts, td = [], None
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(seed)
        policy = make_policy(cfg0.get("policy"), env)
        for done in range(0, slots, piece):
            rollout = env.rollout(min(piece, slots - done), policy, tensordict=td,
                                  auto_reset=td is None, break_when_any_done=False)  # fmt: skip
            parts.append(rollout.select(*read).reshape(len(unfitted), envs, -1))
            td = step_mdp(rollout[..., -1])
    for k, member in enumerate(unfitted):  # joined one model at a time: no second copy
        member.laa.fit_scaling(torch.cat([part[k] for part in parts], dim=1))


def shared_env(cfgs: Sequence[DictConfig], envs_per_model: int, seed: int) -> EnvBase:
    """The first config's env stack over ``envs_per_model`` envs a model, model k's
    ``p``, ``q`` on its envs (``k * envs_per_model ...``), seeded ``seed``."""
    network = config_dict(cfgs[0].network)
    network["p"] = [float(c.network.p) for c in cfgs for _ in range(envs_per_model)]
    network["q"] = [float(c.network.q) for c in cfgs for _ in range(envs_per_model)]
    return make_run_env(cfgs[0], num_envs=envs_per_model * len(cfgs), seed=seed, network=network)


class _Loop:
    """Algorithm 1 for the members in lockstep (the parts of :func:`laa_rl.train.train`)."""

    def __init__(self, members, env, policy_stream, train, plan: Plan, device) -> None:
        self.members, self.env, self.policy_stream = members, env, policy_stream
        self.train, self.plan, self.device = train, plan, device
        self.n_envs, self.k = train.num_envs, len(members)
        self.clock = _Clock(Counters())

    def run(self) -> list[TrainResult | BaseException]:
        train, members = self.train, self.members
        resumed = self._resume_or_fit()
        self.online = None
        if self.env is not None:
            head = StackedOnlineLAA(self.stacked, self.n_envs)
            controls = make_policy(members[0].cfg.get("policy"), self.env)  # the shared env's
            self.online = TensorDictSequential(head, controls)
        for member in members:
            member.logger = make_logger(member.cfg, member.run_dir)
            if resumed:
                trim_csv_logs(member.run_dir / "logs", member.counters.frames)
                if self.clock.slot(self.n_envs) >= self.plan.total_slots:
                    member.logger = None  # finished already: a rerun logs nothing
        self.stacked_loss = make_stacked_loss(self.stacked, train)
        updates_per_step = train.updates_per_step
        self.total_updates = int(self.plan.total_slots * updates_per_step)
        self.snapshots = train.snapshot_updates
        frames_total = self.plan.total_slots * self.n_envs * self.k
        pbar = tqdm(total=frames_total, initial=self.clock.frames * self.k, unit="frame",
                    disable=not train.progress, desc=f"train {self.k} LAAs")  # fmt: skip
        start = time.perf_counter()
        slot, td = 0, None
        for steps in self.plan.chunks:
            if slot < self.clock.slot(self.n_envs):  # done before the resume point
                slot += steps
                continue
            td = self._reset(td, slot)
            data, td = self._collect(td, steps)
            self.replay.extend(data)
            self.clock.advance(self.n_envs, steps, updates_per_step)
            chunk_losses = []
            while self.clock.credit >= 1:
                self.clock.credit -= 1
                if len(self.replay) >= max(train.learning_starts, 1):
                    chunk_losses.append(self._update())
            pbar.update(self.n_envs * steps * self.k)
            log_chunk(members, self.clock, chunk_losses, len(self.replay))
            slot += steps
            self._end_of_chunk(slot)
        pbar.close()
        return self._results(time.perf_counter() - start, resumed)

    # --- set-up --------------------------------------------------------------------------
    def _resume_or_fit(self) -> bool:
        train, members = self.train, self.members
        resume = train.resume
        found = resume_points(members) if resume in ("auto", True) else [None] * self.k
        pairs = list(zip(members, found, strict=True))
        if resume is True and any(f is None for f in found):
            missing = [str(m.run_dir / CHECKPOINT_NAME) for m, f in pairs if f is None]
            raise FileNotFoundError(f"train.resume=true but no checkpoint at {', '.join(missing)}")
        if any(f is not None for f in found) and any(f is None for f in found):
            held = ", ".join(f"{m.run_dir}: {'yes' if f else 'no'}" for m, f in pairs)
            raise CheckpointError(
                f"some runs of this ensemble have a checkpoint and others not ({held})"
            )
        resumed = found[0] is not None
        if not resumed:
            if self.env is None:  # as each lone run: its own warm-up
                for member in members:
                    if not member.laa.scaling_fitted:
                        member.laa.fit_scaling(scaling_rollout(member.cfg))
            else:
                shared_scaling(members)
        self.stacked = StackedLAA([m.laa for m in members]).to(self.device)
        self.params = self.stacked.parameters_in_order()
        self.optimizer = make_optimizer(_Params(self.params), train)
        self.lone_flags = lone_optimizer_flags(self.optimizer)  # before fusing it
        fuse_optimizer(self.optimizer)
        self.replay = StackedReplay(self.k, train.buffer_size, self.device)
        if resumed:
            restore(found, members, self.stacked, self.optimizer, self.replay, self.env,
                     self.policy_stream, train)  # fmt: skip
            self.clock = _Clock(members[0].counters)
        for member in members:
            member.updates_at_round_start = member.counters.updates
        return resumed

    # --- collection --------------------------------------------------------------------
    def _reset(self, td, slot: int):
        """Start the episodes of the models whose episode starts at ``slot``."""
        starting = self.plan.resets(slot)
        if self.env is None:  # each model its own env stack
            tds = td or [None] * self.k
            return [m.env.reset() if go else t for m, t, go in zip(self.members, tds, starting,
                                                                    strict=True)]  # fmt: skip
        if all(starting) or td is None:
            return self.env.reset()
        if not any(starting):
            return td
        mask = torch.tensor(starting, device=td.device).repeat_interleave(self.n_envs)
        td["_reset"] = mask.unsqueeze(-1)
        return self.env.reset(td)

    def _collect(self, td, steps: int):
        with_state = self.train.replay_state == "stored"
        if self.env is None:
            return collect_separate(self.members, self.stacked, td, steps, with_state,
                                     self.clock.segments)  # fmt: skip
        return collect_shared(self.online, self.env, td, steps, self.policy_stream, self.stacked,
                               with_state, self.clock.segments, self.k, self.n_envs)  # fmt: skip

    # --- updates -----------------------------------------------------------------------
    def _update(self) -> torch.Tensor:
        train = self.train
        max_grad_norm = train.max_grad_norm
        return update(self.members, self.stacked, self.params, self.optimizer, self.replay,
                       self.stacked_loss, train.batch_size, train, self.clock,
                       self.total_updates, max_grad_norm)  # fmt: skip

    # --- rounds, checkpoints -------------------------------------------------------------
    def _end_of_chunk(self, slot: int) -> None:
        """Count the rounds that end at ``slot``; snapshots; checkpoints at sync points."""
        ended = self.plan.resets(slot)
        for member, end in zip(self.members, ended, strict=True):
            if end and member.alive:
                member.counters.round += 1
        if all(ended):
            every = self.train.checkpoint_every
            last = slot == self.plan.total_slots
            due = any(m.counters.round % every == 0 for m in self.members) if every > 0 else False
            if every > 0 and (due or last):
                for k, member in enumerate(self.members):
                    if member.alive:
                        self._checkpoint(k, member)
        for k, (member, end) in enumerate(zip(self.members, ended, strict=True)):
            if not (end and member.alive):
                continue
            start, now = member.updates_at_round_start, member.counters.updates
            if any(start < u <= now for u in self.snapshots):
                self._snapshot(k, member)
            member.updates_at_round_start = now

    def _checkpoint(self, k: int, member: Member) -> None:
        laa = self.stacked.to_laa(k, member.laa)
        opt = StateDictOf(member_optimizer_state(self.optimizer, k, self.lone_flags))
        keep = self.train.save_buffer
        buffer = StateDictOf(self.replay.member_state_dict(k, self.train)) if keep else None
        rng = member_rng(member, self.env, self.policy_stream)
        payload = make_payload(member.cfg, laa, opt, buffer, member.counters, rng,
                               save_buffer=keep)  # fmt: skip
        save_checkpoint(member.run_dir / CHECKPOINT_NAME, payload)

    def _snapshot(self, k: int, member: Member) -> None:
        laa = self.stacked.to_laa(k, member.laa)
        opt = StateDictOf(member_optimizer_state(self.optimizer, k, self.lone_flags))
        path = snapshot_path(member.run_dir, member.counters.updates)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = make_payload(member.cfg, laa, opt, None, member.counters, {}, save_buffer=False)
        save_checkpoint(path, payload)

    def _results(self, seconds: float, resumed: bool) -> list[TrainResult | BaseException]:
        results: list[TrainResult | BaseException] = []
        for k, member in enumerate(self.members):
            if member.failure is not None:
                results.append(member.failure)
                continue
            if member.logger is not None:
                member.logger.log_metrics({"train/seconds": seconds}, step=member.counters.frames)
            laa = self.stacked.to_laa(k, member.laa)
            ckpt = member.run_dir / CHECKPOINT_NAME
            results.append(
                TrainResult(
                    model=laa,
                    counters=member.counters,
                    checkpoint=ckpt if ckpt.is_file() else None,
                    losses=member.losses,
                    seconds=seconds,
                    resumed=resumed,
                )
            )
        return results


def fuse_optimizer(optimizer: torch.optim.Optimizer) -> bool:
    """Run the stacked Adam (or AdamW) as torch's fused kernel where the config left the
    implementation to torch: the same update as a lone run's per-tensor Adam to float
    rounding (~1e-7), one kernel for all the tensors instead of a dozen ops on each
    (about 4x faster a step on this CPU). Returns whether it did."""
    if not isinstance(optimizer, torch.optim.Adam):
        return False
    groups = optimizer.param_groups
    unset = all(not g.get("fused") and g.get("foreach") is None for g in groups)
    if not unset or any(g.get("differentiable") or g.get("capturable") for g in groups):
        return False
    if any(p.device.type not in ("cpu", "cuda") for g in groups for p in g["params"]):
        return False
    for group in groups:
        group["fused"], group["foreach"] = True, False
    return True


class _Params:
    """What ``make_optimizer`` reads: ``parameters()``."""

    def __init__(self, params):
        self._params = params

    def parameters(self):
        return iter(self._params)


class _Clock:
    """The counters the models share while they train in lockstep (copied to each alive
    member's :class:`~laa_rl.train.Counters`; the rounds are each model's own)."""

    def __init__(self, counters: Counters) -> None:
        self.frames, self.updates = counters.frames, counters.updates
        self.credit, self.segments = counters.credit, counters.segments

    def slot(self, n_envs: int) -> int:
        """Slots collected so far (per env)."""
        return self.frames // n_envs

    def advance(self, n_envs: int, steps: int, updates_per_step: float) -> None:
        self.segments += n_envs
        self.frames += n_envs * steps
        self.credit += steps * updates_per_step

    def to(self, counters: Counters) -> None:
        counters.frames, counters.updates = self.frames, self.updates
        counters.credit, counters.segments = self.credit, self.segments
