"""``NetworkTransform``: measurements travel to the estimator through a FCFS Geo/Geo/1 queue.

A TorchRL :class:`~torchrl.envs.transforms.Transform` over :class:`laa_rl.network.FCFSQueue`,
usable on any TorchRL env (its keys are arguments), e.g.
``TransformedEnv(GymEnv("Pendulum-v1"), NetworkTransform(0.1, 0.3, in_keys=["observation"]))``.

Where the state lives
---------------------
The queue is variable-size storage (a growing ring buffer of packets per env), so it lives
in the transform (module state), not in the tensordict; the tensordict only receives this
slot's outputs. Consequences, as for any stateful simulator:

* the env must be stepped sequentially (``reset`` then ``step``, ``step``, ...); stepping an
  old tensordict again does not rewind the queue;
* partial resets (``"_reset"`` masks, e.g. from ``step_and_maybe_reset``) empty only the
  queues of the reset envs; the others keep their packets, slot and ``p``, ``q``;
* the queue is (re)built at a full reset whenever the batch shape, payload shape, dtype or
  device changes (batch-unlocked envs such as ``PendulumEnv`` get their batch at reset);
* the queue is not part of ``state_dict()``; under ``SerialEnv``/``ParallelEnv`` every
  worker holds its own queue;
* partial steps (a ``"_step"`` mask in the input) advance only the named envs; the others
  keep their slot and queue and deliver nothing.

Seeding
-------
The queue draws from its own ``torch.Generator``: ``seed`` here, or :meth:`set_seed` (which
``laa_rl.envs.make_env`` calls from ``env.set_seed``). TorchRL's ``env.set_seed`` alone does
not reach transforms. With ``seed=None`` the generator is seeded from torch's global RNG
when the queue is built, so ``torch.manual_seed`` still makes runs reproducible.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from laa_rl import keys
from laa_rl.network.queue import MODES, FCFSQueue, check_varying_ranges
from laa_rl.network.theory import check_probability, check_stable

INT64_MAX = torch.iinfo(torch.int64).max
FORWARD_ERROR = (
    "{} is stateful: it runs inside env.reset / env.step only (it cannot be called on "
    "stored data, e.g. from a replay buffer)."
)


def reset_mask(tensordict: TensorDictBase, reset_key: NestedKey) -> torch.Tensor | None:
    """The partial-reset mask ``[*B]`` under ``reset_key``; ``None`` means "reset every env"."""
    reset = tensordict.get(reset_key, None)
    if reset is None:
        return None
    ndim = tensordict.batch_dims
    if reset.ndim > ndim:
        reset = reset.flatten(ndim, -1).any(-1)
    return reset.to(torch.bool)


def single_reset_key(transform: Transform, reset_key: NestedKey | None) -> NestedKey:
    """``reset_key`` if given, else the one reset key of ``transform``'s parent env."""
    if reset_key is not None:
        return reset_key
    parent = transform.parent
    if parent is None:
        return "_reset"
    reset_keys = parent.reset_keys
    if len(reset_keys) != 1:
        raise ValueError(
            f"{type(transform).__name__} needs one reset key, the env has {reset_keys}; "
            "pass reset_key explicitly"
        )
    return reset_keys[0]


def make_generator(device: torch.device, seed: int | None) -> torch.Generator:
    """A ``torch.Generator`` on ``device``, seeded with ``seed`` (``None``: torch's RNG)."""
    generator = torch.Generator(device=device)
    if seed is None:
        seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
    generator.manual_seed(int(seed))
    return generator


def _check_pq(p, q, mode: str, allow_unstable: bool) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode == "varying":
        return
    check_probability("p", p)
    check_probability("q", q)
    sizes = {v.numel() for v in (p, q) if isinstance(v, torch.Tensor) and v.numel() > 1}
    if len(sizes) > 1:
        raise ValueError(
            f"per-env p and q must have the same number of entries, got {sorted(sizes)}"
        )
    if not allow_unstable:
        check_stable(torch.as_tensor(p).flatten(), torch.as_tensor(q).flatten())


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
        in_keys: the measurement key (exactly one; a packet carries one tensor, so
            concatenate several keys first, e.g. with ``CatTensors``). Defaults to
            ``["measurement"]``.

    Keyword Args:
        mode: ``"fixed"`` or ``"varying"`` (per env and per episode, at every reset,
            ``q`` log-uniform in ``[q_range[0], q_range[1])`` and ``p`` log-uniform in
            ``[p_low, q)``; ``p``/``q`` are then ignored). Defaults to ``"fixed"``.
        q_range, p_low: the varying-mode ranges; default the paper's ``(1e-2, 1)``, ``1e-3``.
        allow_unstable: accept ``p >= q`` (the queue then grows without bound).
        check_finite: raise ``ValueError`` when a NaN/inf measurement reaches the network
            (one host sync per step; ``False`` for speed).
        seed: seed of the queue's generator (see the module docstring).
        capacity: initial ring-buffer capacity per env (it doubles when needed).
        slot_key, delivered_key, delivered_measurement_key, delivered_stamp_key,
        queue_length_key, network_p_key, network_q_key: output keys (defaults from
            :mod:`laa_rl.keys`).
        reset_key: the partial-reset key; defaults to the parent env's only reset key.

    Writes, every slot (shape ``[*B, 1]`` unless said): ``slot`` (int64 ``t``),
    ``delivered`` (bool), ``delivered_measurement`` (``[*B, *F]``, the delivered payload,
    zeros if none), ``delivered_stamp`` (int64, its stamp, ``-1`` if none),
    ``queue_length`` (int64, packets waiting or in service after the slot), ``network_p``
    and ``network_q`` (this episode's probabilities, the measurement's float dtype).
    At reset: slot 0, nothing delivered, empty queue.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(
        ...     GymEnv("Pendulum-v1"), NetworkTransform(0.1, 0.3, in_keys=["observation"])
        ... )
        >>> td = env.rollout(5)
        >>> td["next", "slot"].squeeze(-1)
        tensor([1, 2, 3, 4, 5])
    """

    invertible = False

    def __init__(
        self,
        p: float | torch.Tensor = 0.1,
        q: float | torch.Tensor = 0.3,
        in_keys: Sequence[NestedKey] | None = None,
        *,
        mode: str = "fixed",
        q_range: tuple[float, float] = (1e-2, 1.0),
        p_low: float = 1e-3,
        allow_unstable: bool = False,
        check_finite: bool = True,
        seed: int | None = None,
        capacity: int = 64,
        slot_key: NestedKey = keys.SLOT,
        delivered_key: NestedKey = keys.DELIVERED,
        delivered_measurement_key: NestedKey = keys.DELIVERED_MEASUREMENT,
        delivered_stamp_key: NestedKey = keys.DELIVERED_STAMP,
        queue_length_key: NestedKey = keys.QUEUE_LENGTH,
        network_p_key: NestedKey = keys.NETWORK_P,
        network_q_key: NestedKey = keys.NETWORK_Q,
        reset_key: NestedKey | None = None,
    ) -> None:
        in_keys = [keys.MEASUREMENT] if in_keys is None else list(in_keys)
        if len(in_keys) != 1:
            raise ValueError(f"NetworkTransform takes exactly one in_key, got {in_keys}")
        _check_pq(p, q, mode, allow_unstable)
        check_varying_ranges(q_range, p_low)
        self._key_names = {
            "slot": slot_key,
            "delivered": delivered_key,
            "delivered_measurement": delivered_measurement_key,
            "delivered_stamp": delivered_stamp_key,
            "queue_length": queue_length_key,
            "network_p": network_p_key,
            "network_q": network_q_key,
        }
        super().__init__(in_keys=in_keys, out_keys=list(self._key_names.values()))
        self.p, self.q, self.mode = p, q, mode
        self.q_range, self.p_low = q_range, p_low
        self.allow_unstable, self.check_finite = allow_unstable, check_finite
        self.capacity = capacity
        self._seed = seed
        self._reset_key = reset_key
        self.queue: FCFSQueue | None = None

    # ------------------------------------------------------------------------- seeding
    def set_seed(self, seed: int | None) -> None:
        """Seed the queue's generator (now if the queue exists, else when it is built)."""
        self._seed = seed
        if self.queue is not None:
            self.queue.manual_seed(seed)

    @property
    def reset_key(self) -> NestedKey:
        return single_reset_key(self, self._reset_key)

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
        measurement = tensordict_reset.get(self.in_keys[0])
        mask = reset_mask(tensordict, self.reset_key)
        if not self._queue_matches(measurement, batch_size):
            self.queue = self._build_queue(measurement, batch_size)  # fresh: all reset
        else:
            self.queue.reset(None if mask is None else mask.reshape(-1))
        n = batch_size.numel()
        zeros = torch.zeros(n, dtype=torch.bool, device=measurement.device)
        nothing = torch.zeros_like(measurement)
        no_stamp = torch.full((n,), -1, dtype=torch.int64, device=measurement.device)
        return self._write(tensordict_reset, zeros, nothing, no_stamp)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.queue is None:
            raise RuntimeError("NetworkTransform: call env.reset() before env.step()")
        measurement = next_tensordict.get(self.in_keys[0])
        queue = self.queue
        payload = measurement.reshape(queue.num_envs, *queue.payload_shape)
        delivery = queue.step(payload, active=tensordict.get("_step", None))
        payload = delivery.payload.view(measurement.shape)
        return self._write(next_tensordict, delivery.delivered, payload, delivery.stamp)

    def _write(
        self,
        td: TensorDictBase,
        delivered: torch.Tensor,
        payload: torch.Tensor,
        stamp: torch.Tensor,
    ) -> TensorDictBase:
        queue, names = self.queue, self._key_names
        shape = (*td.batch_size, 1)
        dtype = payload.dtype if payload.dtype.is_floating_point else torch.float32
        td.set(names["slot"], queue.slot.view(shape))
        td.set(names["delivered"], delivered.view(shape))
        td.set(names["delivered_measurement"], payload)
        td.set(names["delivered_stamp"], stamp.view(shape))
        td.set(names["queue_length"], queue.length.view(shape))
        # fresh copies (one op for both): TorchRL may write into a tensordict's entries
        pq = queue.probabilities.to(dtype, copy=True)
        td.set(names["network_p"], pq[0].view(shape))
        td.set(names["network_q"], pq[1].view(shape))
        return td

    # --------------------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        parent = self.parent
        if parent is not None and parent.batch_locked:
            self._check_batch(batch)
        in_spec = observation_spec[self.in_keys[0]]
        names, device = self._key_names, observation_spec.device
        shape = (*batch, 1)
        dtype = in_spec.dtype if in_spec.dtype.is_floating_point else torch.float32

        def count(low: int) -> Bounded:
            return Bounded(low, INT64_MAX, shape=shape, dtype=torch.int64, device=device)

        def prob() -> Bounded:
            return Bounded(0.0, 1.0, shape=shape, dtype=dtype, device=device)

        observation_spec[names["slot"]] = count(0)
        observation_spec[names["delivered"]] = Categorical(
            2, shape=shape, dtype=torch.bool, device=device
        )
        observation_spec[names["delivered_measurement"]] = Unbounded(
            shape=in_spec.shape, dtype=in_spec.dtype, device=device
        )
        observation_spec[names["delivered_stamp"]] = count(-1)
        observation_spec[names["queue_length"]] = count(0)
        observation_spec[names["network_p"]] = prob()
        observation_spec[names["network_q"]] = prob()
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(FORWARD_ERROR.format(type(self).__name__))
