"""``NetworkTransform``: measurements travel to the estimator through a network model.

A TorchRL :class:`~torchrl.envs.transforms.Transform` over a batched network simulator: the
paper's FCFS Geo/Geo/1 queue :class:`laa_rl.network.FCFSQueue` by default, or any model of
:mod:`laa_rl.network.models` (``model=LCFSPreemptive()``, ``model=FixedDelay(delay=3)``,
...). Usable on any TorchRL env (its keys are arguments), e.g.
``TransformedEnv(GymEnv("Pendulum-v1"), NetworkTransform(0.1, 0.3, in_keys=["observation"]))``.

Where the state lives
---------------------
The queue is variable-size storage (a growing ring buffer of packets per env), so it lives
in the transform (module state), not in the tensordict: carrying it there would put the
whole buffer into every step of a rollout or replay buffer. The tensordict receives this
slot's outputs only. The queue behaves like a TorchRL transform's buffers:

* the simulator is an ``nn.Module``, the transform's submodule ``queue`` (built at the
  first reset), so ``.to(device)`` moves it (the generator is rebuilt on the new device,
  seeded from the old one) and ``state_dict()`` / ``load_state_dict()`` save and restore it
  exactly (its own extra state: :mod:`laa_rl.network.base`); the transform's extra state
  holds the simulator's class and settings, so a transform whose queue is not built yet
  builds it before loading;
* ``clone()`` gives an independent copy (same packets and generator state);
* under ``SerialEnv``/``ParallelEnv`` every worker holds its own queue.

As for any stateful simulator, the env is stepped sequentially (``reset`` then ``step``,
``step``, ...): stepping an old tensordict again does not rewind the queue. Partial resets
(``"_reset"`` masks, e.g. from ``step_and_maybe_reset``, or a base env's native auto-reset)
empty only the queues of the reset envs; the others keep their packets, slot and ``p``,
``q``. Partial steps (a ``"_step"`` mask) advance only the named envs. The queue is
(re)built at a full reset whenever the batch shape, payload shape, dtype or device changes
(batch-unlocked envs such as ``PendulumEnv`` get their batch at reset).

Seeding
-------
The queue draws from its own ``torch.Generator``, in blocks of slots (see
:class:`~laa_rl.network.FCFSQueue`). ``seed=<int>`` or :meth:`NetworkTransform.set_seed`
pins it; with ``seed=None`` it follows torch's global RNG (re-seeded from it at every full
reset and after a ``torch.manual_seed``), which is how TorchRL's ``set_seed`` path reaches
it (see :mod:`laa_rl.transforms._common`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from laa_rl import keys
from laa_rl.checks import all_finite, check_choice, check_seed
from laa_rl.network.models import SIMULATORS, NetworkModel
from laa_rl.network.queue import MODES, FCFSQueue
from laa_rl.network.rates import check_fixed_rates, check_varying_ranges
from laa_rl.network.seeding import torch_seed_epoch
from laa_rl.transforms._common import (
    FORWARD_ERROR,
    INT64_MAX,
    float_dtype,
    native_autoreset,
    one_key,
    read,
    require,
    require_spec,
    reset_mask,
    single_reset_key,
    write,
)

IN_KEY_HINT = (
    "pass in_keys=[<the key of the measurement>] (a packet carries one tensor: concatenate "
    "several keys first, e.g. with CatTensors)"
)


class NetworkTransform(Transform):
    """Sends the measurement through a FCFS queue; writes what the network delivers.

    Timing (see :mod:`laa_rl.keys`): slot ``t = 0`` is the reset (no packet); in every
    ``env.step`` the new measurement ``y(t+1)`` joins the queue with probability ``p``
    (stamp ``t + 1``), then the head of the queue is delivered with probability ``q``.
    Queue details: :class:`laa_rl.network.FCFSQueue` (infinite, growing buffer; nothing is
    ever dropped).

    Args:
        p: arrival probability per slot in ``(0, 1]``; float, or a tensor with one entry
            per env (``batch_size.numel()`` entries, or shape ``batch_size``). Fixed mode.
        q: service success probability per slot in ``(0, 1]``, same forms as ``p``.
        in_keys: the measurement key: one key, or a list of one (a packet carries one
            tensor, of any shape ``[*B, *F]`` and dtype). Defaults to ``"measurement"``.
        out_keys: the key of the delivered payload (one key). Defaults to
            ``"delivered_measurement"``.

    Keyword Args:
        mode: ``"fixed"`` or ``"varying"`` (per env and per episode, at every reset,
            ``q`` log-uniform in ``[q_range[0], q_range[1])`` and ``p`` log-uniform in
            ``[p_low, q)``; ``p``/``q`` are then ignored). Defaults to ``"fixed"``.
        q_range, p_low: the varying-mode ranges; default the paper's ``(1e-2, 1)``, ``1e-3``.
        allow_unstable: accept ``p >= q`` (the queue then grows without bound).
        check_finite: raise ``ValueError`` when a NaN/inf measurement reaches the network,
            or comes out of a reset as ``y(0)`` (one host sync per step; ``False`` for
            speed).
        diagnostics: also write ``queue_length``, ``network_p``, ``network_q``,
            ``network_dropped`` and ``network_lost`` every slot (default ``False``: five keys
            fewer per step).
        model: the network model (:mod:`laa_rl.network.models`); ``None``: the paper's FCFS
            queue with an infinite buffer (``FCFS()`` builds the same). ``p``, ``q`` and the
            mode are the model's arrival and service probabilities.
        seed: seed of the queue's generator (``None``: follows torch's global RNG; see the
            module docstring).
        capacity: initial ring-buffer capacity per env (it doubles when needed).
        slot_key, delivered_key, delivered_stamp_key, queue_length_key, network_p_key,
        network_q_key: the other output keys (defaults from :mod:`laa_rl.keys`).
        reset_key: the partial-reset key; defaults to the parent env's only reset key.

    Writes, every slot (shape ``[*B, 1]`` unless said): ``slot`` (int64 ``t``),
    ``delivered`` (bool), ``delivered_measurement`` (``[*B, *F]``, the delivered payload in
    the measurement's dtype, zeros if none), ``delivered_stamp`` (int64, its stamp, ``-1``
    if none); with ``diagnostics``: ``queue_length`` (int64, packets waiting or in service
    after the slot), ``network_p`` and ``network_q`` (this episode's probabilities, in the
    measurement's float dtype, float32 for integer measurements). At reset: slot 0, nothing
    delivered, empty queue.

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from laa_rl.transforms import NetworkTransform
        >>> env = TransformedEnv(
        ...     GymEnv("Pendulum-v1"),
        ...     NetworkTransform(0.3, 0.5, in_keys=["observation"], seed=0),
        ... )
        >>> td = env.rollout(6)
        >>> td["next", "slot"].squeeze(-1)
        tensor([1, 2, 3, 4, 5, 6])
        >>> delivered = td["next", "delivered"].squeeze(-1)
        >>> stamps = td["next", "delivered_stamp"].squeeze(-1)
        >>> bool((stamps[~delivered] == -1).all()), bool((stamps[delivered] >= 1).all())
        (True, True)
        >>> td["next", "delivered_measurement"].shape  # the payload keeps its shape
        torch.Size([6, 3])
    """

    invertible = False

    def __init__(
        self,
        p: float | torch.Tensor = 0.1,
        q: float | torch.Tensor = 0.3,
        in_keys: NestedKey | Sequence[NestedKey] | None = None,
        out_keys: NestedKey | Sequence[NestedKey] | None = None,
        *,
        mode: str = "fixed",
        q_range: tuple[float, float] = (1e-2, 1.0),
        p_low: float = 1e-3,
        allow_unstable: bool = False,
        check_finite: bool = True,
        diagnostics: bool = False,
        seed: int | None = None,
        capacity: int = 64,
        slot_key: NestedKey = keys.SLOT,
        delivered_key: NestedKey = keys.DELIVERED,
        delivered_stamp_key: NestedKey = keys.DELIVERED_STAMP,
        queue_length_key: NestedKey = keys.QUEUE_LENGTH,
        network_p_key: NestedKey = keys.NETWORK_P,
        network_q_key: NestedKey = keys.NETWORK_Q,
        reset_key: NestedKey | None = None,
        model: NetworkModel | None = None,
        network_dropped_key: NestedKey = keys.NETWORK_DROPPED,
        network_lost_key: NestedKey = keys.NETWORK_LOST,
    ) -> None:
        if model is not None and not isinstance(model, NetworkModel):
            raise ValueError(
                f"model must be a laa_rl.network.models.NetworkModel (or None), got {model!r}"
            )
        in_key = one_key(in_keys, "NetworkTransform in_keys", keys.MEASUREMENT)
        out_key = one_key(out_keys, "NetworkTransform out_keys", keys.DELIVERED_MEASUREMENT)
        check_choice("mode", mode, MODES)
        if mode == "fixed":
            check_fixed_rates(p, q, allow_unstable or not _grows_unbounded(model))
        check_varying_ranges(q_range, p_low)
        check_seed(seed)
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.p, self.q, self.mode = p, q, mode
        self.q_range, self.p_low = q_range, p_low
        self.allow_unstable, self.check_finite = allow_unstable, check_finite
        self.diagnostics = diagnostics
        self.capacity = capacity
        self.slot_key, self.delivered_key = slot_key, delivered_key
        self.delivered_stamp_key, self.queue_length_key = delivered_stamp_key, queue_length_key
        self.network_p_key, self.network_q_key = network_p_key, network_q_key
        self._seed = seed
        self._seed_epoch = -1  # torch_seed_epoch() when last seeded from the global RNG
        self._reset_key = reset_key
        self.model = model
        self.network_dropped_key, self.network_lost_key = network_dropped_key, network_lost_key
        self.queue: FCFSQueue | None = None
        self.register_load_state_dict_pre_hook(_convert_old_state)

    @property
    def written_keys(self) -> list[NestedKey]:
        """Every key written per slot (``out_keys`` and the bookkeeping keys)."""
        written = [self.slot_key, self.delivered_key, self.out_keys[0], self.delivered_stamp_key]
        if self.diagnostics:
            written += [self.queue_length_key, self.network_p_key, self.network_q_key]
            written += [self.network_dropped_key, self.network_lost_key]
        return written

    # ------------------------------------------------------------------------- seeding
    def set_seed(self, seed: int | None) -> None:
        """Seed the queue's generator (now if the queue exists, else when it is built);
        ``None`` goes back to following torch's global RNG."""
        check_seed(seed)
        self._seed = seed
        if self.queue is not None:
            self.queue.manual_seed(seed)
            self._seed_epoch = torch_seed_epoch()

    def _follow_torch_seed(self, now: bool = False) -> None:
        """``seed=None``: re-seed the queue from torch's global RNG ``now`` (a full reset),
        or when ``torch.manual_seed`` has re-seeded that RNG since it last did
        (:func:`laa_rl.network.seeding.torch_seed_epoch`)."""
        if self._seed is None and (now or torch_seed_epoch() != self._seed_epoch):
            self.queue.manual_seed(None)
            self._seed_epoch = torch_seed_epoch()

    def generators(self) -> dict[str, torch.Generator]:
        """The transform's random stream by name (for checkpoints: :mod:`laa_rl.rng`):
        ``"queue"`` once the first reset has built the queue, else none."""
        return {} if self.queue is None else {"queue": self.queue.generator}

    @property
    def reset_key(self) -> NestedKey:
        return single_reset_key(self, self._reset_key)

    # ----------------------------------------------------------- state follows the module
    def clone(self) -> NetworkTransform:
        """A copy with no parent and its own queue (same packets and generator state):
        TorchRL's ``Transform.clone`` shares the submodules, so the queue is copied."""
        other = super().clone()
        if self.queue is not None:
            other.queue = self.queue.clone()
        return other

    def get_extra_state(self) -> dict[str, Any]:
        queue = self.queue
        return {
            "seed": self._seed,
            "simulator": None if queue is None else type(queue).__name__,
            "settings": None if queue is None else queue.settings,
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        # loaded before the submodule: build the saved simulator, whose own state loads next
        self._seed = state["seed"]
        self.queue = None
        if state["simulator"] is not None:
            self.queue = SIMULATORS[state["simulator"]](**state["settings"], seed=0)
        self._seed_epoch = torch_seed_epoch()  # the loaded stream runs on from here

    # --------------------------------------------------------------------------- queue
    def _num_envs_of_pq(self) -> int:
        sizes = [v.numel() for v in (self.p, self.q) if isinstance(v, torch.Tensor)]
        return max(sizes, default=1)

    def _check_batch(self, batch_size: torch.Size) -> None:
        n_pq = self._num_envs_of_pq()
        if self.mode == "fixed" and n_pq > 1 and n_pq != batch_size.numel():
            raise ValueError(
                f"per-env p/q have {n_pq} entries but the env batch {tuple(batch_size)} has "
                f"{batch_size.numel()} envs"
            )

    def _build_queue(self, measurement: torch.Tensor, batch_size: torch.Size) -> FCFSQueue:
        self._check_batch(batch_size)
        if self.model is not None:
            rates = {
                "p": self.p,
                "q": self.q,
                "mode": self.mode,
                "q_range": self.q_range,
                "p_low": self.p_low,
                "allow_unstable": self.allow_unstable,
            }
            return self.model.build(
                batch_size.numel(),
                measurement.shape[len(batch_size) :],
                rates=rates,
                check_finite=self.check_finite,
                capacity=self.capacity,
                dtype=measurement.dtype,
                device=measurement.device,
                seed=self._seed,
            )
        return FCFSQueue(
            batch_size.numel(),
            measurement.shape[len(batch_size) :],
            self.p,
            self.q,
            mode=self.mode,
            q_range=self.q_range,
            p_low=self.p_low,
            allow_unstable=self.allow_unstable,
            check_finite=self.check_finite,
            capacity=self.capacity,
            dtype=measurement.dtype,
            device=measurement.device,
            seed=self._seed,
        )

    def _queue_matches(self, measurement: torch.Tensor, batch_size: torch.Size) -> bool:
        queue = self.queue
        return (
            queue is not None
            and queue.num_envs == batch_size.numel()
            and queue.payload_shape == measurement.shape[len(batch_size) :]
            and queue.dtype == measurement.dtype
            and queue.device == measurement.device
        )

    # ------------------------------------------------------------------------ reset/step
    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch_size = tensordict_reset.batch_size
        measurement = require(tensordict_reset, self.in_keys[0], "NetworkTransform", IN_KEY_HINT)
        if self.check_finite and not all_finite(measurement):
            raise ValueError(
                "a non-finite (NaN/inf) measurement y(0) came out of the reset (the age layer "
                "would hold it as y~(0)); check the system, or pass check_finite=False to "
                "skip this check"
            )
        mask = reset_mask(tensordict, self.reset_key)
        if not self._queue_matches(measurement, batch_size):
            self.queue = self._build_queue(measurement, batch_size)  # fresh: all reset
            self._seed_epoch = torch_seed_epoch()
        elif mask is None:
            self.queue.reset()
            self._follow_torch_seed(now=True)
        else:
            self.queue.reset(mask.reshape(-1))
            self._follow_torch_seed()
        num_envs, device = batch_size.numel(), measurement.device
        nothing = torch.zeros(num_envs, dtype=torch.bool, device=device)
        no_stamp = torch.full((num_envs,), -1, dtype=torch.int64, device=device)
        return self._write(tensordict_reset, nothing, torch.zeros_like(measurement), no_stamp)

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        """A base env that reset some envs itself: empty their queues as a reset would."""
        return native_autoreset(self, tensordict, tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        queue = self.queue
        if queue is None:
            raise RuntimeError("NetworkTransform: call env.reset() before env.step()")
        self._follow_torch_seed()
        measurement = read(next_tensordict, self.in_keys[0])
        if measurement is None:
            require(next_tensordict, self.in_keys[0], "NetworkTransform", IN_KEY_HINT)
        payload = measurement.reshape(queue.num_envs, *queue.payload_shape)
        delivery = queue.step(payload, active=read(tensordict, "_step"))
        payload = delivery.payload
        if payload.shape != measurement.shape:
            payload = payload.view(measurement.shape)
        return self._write(next_tensordict, delivery.delivered, payload, delivery.stamp)

    def _write(
        self,
        td: TensorDictBase,
        delivered: torch.Tensor,
        payload: torch.Tensor,
        stamp: torch.Tensor,
    ) -> TensorDictBase:
        # queue.slot is a view of the queue's state, which is replaced (never written in
        # place) every slot, so the tensordict may keep it
        queue, shape = self.queue, (*td.batch_size, 1)
        write(td, self.slot_key, queue.slot.view(shape))
        write(td, self.delivered_key, delivered.view(shape))
        write(td, self.out_keys[0], payload)
        write(td, self.delivered_stamp_key, stamp.view(shape))
        if self.diagnostics:
            write(td, self.queue_length_key, queue.length.view(shape))
            # fresh copies (one op for both): TorchRL may write into a tensordict's entries
            pq = queue.probabilities.to(float_dtype(payload.dtype), copy=True)
            write(td, self.network_p_key, pq[0].view(shape))
            write(td, self.network_q_key, pq[1].view(shape))
            dropped, lost = _drop_counts(queue)
            write(td, self.network_dropped_key, dropped.view(shape))
            write(td, self.network_lost_key, lost.view(shape))
        return td

    # --------------------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        parent = self.parent
        if parent is not None:
            _ = self.reset_key  # a nested one is refused here, before any reset
            if parent.batch_locked:
                self._check_batch(batch)
        in_spec = require_spec(observation_spec, self.in_keys[0], "NetworkTransform", IN_KEY_HINT)
        device, shape = observation_spec.device, (*batch, 1)

        def count(low: int) -> Bounded:
            return Bounded(low, INT64_MAX, shape=shape, dtype=torch.int64, device=device)

        observation_spec[self.slot_key] = count(0)
        observation_spec[self.delivered_key] = Categorical(
            2, shape=shape, dtype=torch.bool, device=device
        )
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=in_spec.shape, dtype=in_spec.dtype, device=device
        )
        observation_spec[self.delivered_stamp_key] = count(-1)
        if self.diagnostics:
            dtype = float_dtype(in_spec.dtype)
            observation_spec[self.queue_length_key] = count(0)
            for key in (self.network_p_key, self.network_q_key):
                observation_spec[key] = Bounded(0.0, 1.0, shape=shape, dtype=dtype, device=device)
            observation_spec[self.network_dropped_key] = count(0)
            observation_spec[self.network_lost_key] = count(0)
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(FORWARD_ERROR.format(type(self).__name__))


def _convert_old_state(transform: NetworkTransform, state_dict: dict, prefix: str, *_) -> None:
    """``load_state_dict``'s pre hook: an extra state saved by laa-rl before the simulators
    were modules (the queue's attributes under ``"queue"``, an inner FCFS queue's under
    ``"queue"`` of those) becomes today's: the simulator, built from this transform's
    settings, and its state under ``"queue."``."""
    state = state_dict.get(f"{prefix}_extra_state")
    if not isinstance(state, dict) or "queue" not in state:
        return
    old = state["queue"]
    state_dict[f"{prefix}_extra_state"] = {"seed": state["seed"], "simulator": None}
    if old is None:
        return
    batch = torch.Size((old["num_envs"],))
    payload = torch.empty((*batch, *old["payload_shape"]), dtype=old["dtype"], device=old["device"])
    queue = transform._build_queue(payload, batch)
    state_dict[f"{prefix}_extra_state"].update(
        simulator=type(queue).__name__, settings=queue.settings
    )
    path = f"{prefix}queue."
    while queue is not None:  # (UnboundedFCFS: its inner queue's state too)
        state_dict[f"{path}_extra_state"] = {
            "settings": queue.settings,
            "state": {name: old[name] for name in queue._SAVED},
            "generator": old["generator_state"],
        }
        queue, old, path = getattr(queue, "queue", None), old.get("queue"), f"{path}queue."


def _grows_unbounded(model: NetworkModel | None) -> bool:
    """The model's buffer can grow without bound when ``p >= q`` (an infinite FCFS buffer
    with Bernoulli service)."""
    if model is None:
        return True
    return getattr(model, "buffer", 0) is None and getattr(model, "service_trace", 0) is None


def _drop_counts(queue) -> tuple[torch.Tensor, torch.Tensor]:
    """int64 ``[N]`` ``(dropped, lost)`` since the reset (the infinite FCFS queue loses
    nothing: zeros)."""
    if isinstance(queue, FCFSQueue):
        zeros = torch.zeros_like(queue.slot)
        return zeros, zeros
    return queue.dropped, queue.lost
