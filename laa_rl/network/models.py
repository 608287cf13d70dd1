"""The network models: what a :class:`~laa_rl.transforms.NetworkTransform` simulates.

A model holds a discipline's parameters, checked at construction, and builds the batched
simulator for an env batch (:meth:`NetworkModel.build`). The arrival probability ``p`` and
the service probability ``q`` (fixed, or drawn per episode in varying mode) belong to the
transform and reach every model; the model adds its own parameters. Each scalar parameter
is a number or a ``[low, high]`` pair drawn per env and episode
(:mod:`laa_rl.network.params`). Every model takes the erasure channel:

* ``loss``: each delivered packet is erased with this probability (i.i.d.);
* ``gilbert_elliott``: ``{"good_to_bad", "bad_to_good", "loss_good", "loss_bad"}``, a
  two-state channel that moves once a slot and erases a delivered packet with its state's
  probability (bursty loss).

Queue disciplines (:class:`FCFS`, :class:`LCFSPreemptive`, :class:`Blocking`,
:class:`Replace`) also take ``service_trace``: a delivery-opportunity trace (mahimahi's
format, :mod:`laa_rl.network.traces`) that replaces the Bernoulli ``q`` service coin (``q``
is then unused). Traces need the slot length ``dt`` in seconds (the system's).

Config: ``conf/network/model/<name>.yaml`` holds a ``_target_`` per model; Hydra's
``instantiate`` builds it (``network/model=<name>`` on the command line). Pure torch.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch

from laa_rl.checks import check_choice, check_int
from laa_rl.network.buffer import DROP_POLICIES, MAX_BUFFER, BufferedQueue
from laa_rl.network.chain import chain_average_age
from laa_rl.network.delay import DelayLine
from laa_rl.network.params import Range, check_pmf, parameter_range
from laa_rl.network.queue import FCFSQueue
from laa_rl.network.simulator import GILBERT_ELLIOTT_KEYS, SlotNetwork
from laa_rl.network.theory import DISCIPLINES, average_age
from laa_rl.network.traces import load_opportunity_trace, load_packet_trace
from laa_rl.network.unbounded import UnboundedFCFS

__all__ = [
    "MODELS",
    "SIMULATORS",
    "Blocking",
    "FCFS",
    "FixedDelay",
    "LCFSPreemptive",
    "NetworkModel",
    "PacketTrace",
    "RandomDelay",
    "Replace",
]

#: the simulator classes a transform may hold (restored by name from a saved state)
SIMULATORS = {cls.__name__: cls for cls in (FCFSQueue, BufferedQueue, DelayLine, UnboundedFCFS)}
_MAX_DELAY = 2**20  # slots: the largest delay a bounded delay model may be given


class NetworkModel(ABC):
    """Base of the network models: the erasure channel and the build arguments.

    Keyword Args:
        loss: i.i.d. erasure probability in ``[0, 1]`` of a delivered packet (a number, or
            a ``[low, high]`` pair drawn per env and episode); ``None``: no loss.
        gilbert_elliott: a mapping of :data:`~laa_rl.network.simulator.GILBERT_ELLIOTT_KEYS`
            to probabilities (numbers or pairs); ``None``: no bursty loss. Not with ``loss``.
    """

    #: the config name (``conf/network/model/<name>.yaml``)
    name: ClassVar[str] = ""
    #: ``laa_rl.network.average_age``'s discipline of this model (``None``: no theory)
    discipline: ClassVar[str | None] = None
    #: the settings the repr shows (those not ``None``)
    shown: ClassVar[tuple[str, ...]] = ("loss", "gilbert_elliott")

    def __init__(
        self,
        *,
        loss: float | Sequence[float] | None = None,
        gilbert_elliott: Mapping[str, float | Sequence[float]] | None = None,
    ) -> None:
        if loss is not None and gilbert_elliott is not None:
            raise ValueError("give loss (i.i.d.) or gilbert_elliott (bursty), not both")
        self.loss = None if loss is None else parameter_range("loss", loss)
        self.gilbert_elliott = None
        if gilbert_elliott is not None:
            if not isinstance(gilbert_elliott, Mapping):
                raise ValueError(
                    f"gilbert_elliott must be a mapping of {GILBERT_ELLIOTT_KEYS}, got "
                    f"{gilbert_elliott!r}"
                )
            given = set(gilbert_elliott)
            if given != set(GILBERT_ELLIOTT_KEYS):
                raise ValueError(
                    f"gilbert_elliott needs exactly the keys {GILBERT_ELLIOTT_KEYS}, got "
                    f"{sorted(given)}"
                )
            self.gilbert_elliott = {
                k: parameter_range(f"gilbert_elliott.{k}", gilbert_elliott[k])
                for k in GILBERT_ELLIOTT_KEYS
            }

    @property
    def lossless(self) -> bool:
        """No erasure channel is configured (or its loss is 0)."""
        return self.gilbert_elliott is None and (self.loss is None or self.loss == (0, 0))

    def shared(self) -> dict[str, Any]:
        """The erasure settings of :class:`~laa_rl.network.simulator.SlotNetwork`."""
        return {
            "loss": None if self.lossless else self.loss,
            "gilbert_elliott": self.gilbert_elliott,
        }

    def mean_age(self, p: float, q: float) -> float | None:
        """The long-run mean age (slots) at fixed ``p``, ``q``, where theory gives it
        (a closed form or the exact chain); ``None`` otherwise."""
        return None

    @abstractmethod
    def build(
        self,
        num_envs: int,
        payload_shape: Sequence[int],
        *,
        rates: Mapping[str, Any],
        check_finite: bool = True,
        capacity: int = 64,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ):
        """The batched simulator of this model for ``num_envs`` envs.

        ``rates``: ``{"p", "q", "mode", "q_range", "p_low", "allow_unstable"}`` of the
        transform. Returns an object with :class:`~laa_rl.network.FCFSQueue`'s interface
        (``step``, ``reset``, ``slot``, ``clone``, ``state_dict`` ...)."""

    def __repr__(self) -> str:
        settings = {k: getattr(self, k) for k in self.shown if getattr(self, k) is not None}
        return f"{type(self).__name__}({settings})"


def _slot_kwargs(rates: Mapping[str, Any], **kwargs) -> dict[str, Any]:
    """:class:`SlotNetwork` keyword arguments from the transform's rates."""
    keys = ("p", "q", "mode", "q_range", "p_low")
    return {**{k: rates[k] for k in keys if k in rates}, **kwargs}


class _QueueModel(NetworkModel):
    """A single-server discipline: takes a delivery-opportunity ``service_trace``.

    Keyword Args:
        service_trace: path of a mahimahi trace of delivery opportunities (``None``:
            Bernoulli ``q`` service).
        dt: the slot length in seconds the trace is quantised to (needed with a trace).
        loss, gilbert_elliott: the erasure channel (:class:`NetworkModel`).
    """

    buffer: int | None = None
    drop: str = "arrival"
    shown = (*NetworkModel.shown, "service_trace", "dt")

    def __init__(self, *, service_trace: str | None = None, dt: float | None = None, **erasure):
        super().__init__(**erasure)
        self.service_trace, self.dt = service_trace, dt
        self._opportunities = None
        if service_trace is not None:
            if dt is None:
                raise ValueError("service_trace needs dt, the slot length in seconds")
            self._opportunities = load_opportunity_trace(service_trace, dt)

    def mean_age(self, p: float, q: float) -> float | None:
        ranges = [self.loss, *(self.gilbert_elliott or {}).values()]
        if self._opportunities is not None or any(r and r[0] != r[1] for r in ranges):
            return None  # a trace, or parameters drawn per episode
        if self.buffer is None:
            return float(average_age(p, q)) if self.lossless and p < q else None
        if self.lossless and self.discipline in DISCIPLINES and self.discipline != "fcfs":
            return float(average_age(p, q, self.discipline))
        loss = 0.0 if self.loss is None else self.loss[0]
        channel = None
        if self.gilbert_elliott is not None:
            channel = {k: v[0] for k, v in self.gilbert_elliott.items()}
        return chain_average_age(
            p, q, buffer=self.buffer, drop=self.drop, loss=loss, gilbert_elliott=channel
        )

    def build(
        self,
        num_envs,
        payload_shape,
        *,
        rates,
        check_finite=True,
        capacity=64,
        dtype=torch.float32,
        device=None,
        seed=None,
    ):
        common = dict(check_finite=check_finite, dtype=dtype, device=device, seed=seed)
        stable = not rates.get("allow_unstable", False) and self.buffer is None
        if self.buffer is None and self.lossless and self._opportunities is None:
            return FCFSQueue(
                num_envs,
                payload_shape,
                rates["p"],
                rates["q"],
                mode=rates.get("mode", "fixed"),
                q_range=rates.get("q_range", (1e-2, 1.0)),
                p_low=rates.get("p_low", 1e-3),
                allow_unstable=rates.get("allow_unstable", False),
                capacity=capacity,
                **common,
            )
        kwargs = _slot_kwargs(
            rates,
            stable_check=stable and self._opportunities is None,
            opportunities=self._opportunities,
            **self.shared(),
            **common,
        )
        if self.buffer is None:
            return UnboundedFCFS(num_envs, payload_shape, capacity=capacity, **kwargs)
        return BufferedQueue(num_envs, payload_shape, buffer=self.buffer, drop=self.drop, **kwargs)


class FCFS(_QueueModel):
    """First come, first served: the paper's Geo/Geo/1 queue (the default model).

    Keyword Args:
        buffer: the packets the system holds (waiting or in service), ``>= 1``; ``None``:
            infinite (the paper's queue, :class:`~laa_rl.network.FCFSQueue`).
        drop: with a finite buffer, what a packet arriving to a full one does:
            ``"arrival"`` (it is dropped), ``"oldest"`` (the head is dropped), or ``"newest"``
            (it replaces the last one); see :mod:`laa_rl.network.buffer`.
        service_trace, dt, loss, gilbert_elliott: see :class:`_QueueModel`.
    """

    name = "fcfs"
    discipline = "fcfs"
    shown = (*_QueueModel.shown, "buffer", "drop")

    def __init__(self, *, buffer: int | None = None, drop: str = "arrival", **kwargs) -> None:
        if buffer is not None:
            check_int("buffer", buffer, 1)
            if buffer > MAX_BUFFER:
                raise ValueError(
                    f"buffer must be 1..{MAX_BUFFER} packets, got {buffer} (buffer=None: the "
                    "infinite FCFS queue)"
                )
        check_choice("drop", drop, DROP_POLICIES)
        if buffer is None and drop != "arrival":
            raise ValueError(f"drop={drop!r} needs a finite buffer (buffer=K); got buffer=None")
        super().__init__(**kwargs)
        self.buffer, self.drop = buffer, drop


class LCFSPreemptive(_QueueModel):
    """Last come, first served with preemption: the newest packet replaces the one in
    service (which is dropped); the system holds only the newest packet."""

    name, discipline = "lcfs_preemptive", "lcfs_preemptive"
    buffer, drop = 1, "oldest"


class Blocking(_QueueModel):
    """Geo/Geo/1/1 blocking: a packet arriving while one is in service is dropped."""

    name, discipline = "blocking", "blocking"
    buffer, drop = 1, "arrival"


class Replace(_QueueModel):
    """Geo/Geo/1/2*: one packet in service and one waiting place that the newest arrival
    takes (the packet waiting there is dropped)."""

    name, discipline = "replace", "replace"
    buffer, drop = 2, "newest"


class RandomDelay(NetworkModel):
    """Independent per-packet delays: packets overtake each other (out of order).

    Each packet that arrives (Bernoulli ``p``) is delivered ``D`` slots later
    (:mod:`laa_rl.network.delay`).

    Keyword Args:
        distribution: ``"geometric"`` (``P(D = k) = (1 - q)^k q``, the transform's ``q``),
            ``"uniform"`` (on ``{low, ..., high}``) or ``"pmf"`` (``P(D = k) = pmf[k]``).
        low, high: the uniform delay's ends in slots (ints, ``0 <= low <= high``).
        pmf: the delay pmf over ``0, 1, ...`` slots (entries ``>= 0`` summing to 1).
        loss, gilbert_elliott: the erasure channel (:class:`NetworkModel`).
    """

    name = "random_delay"
    shown = (*NetworkModel.shown, "distribution", "low", "high", "pmf")

    def __init__(
        self,
        *,
        distribution: str = "geometric",
        low: int = 0,
        high: int = 0,
        pmf: Sequence[float] | None = None,
        **erasure,
    ) -> None:
        check_choice("distribution", distribution, ("geometric", "uniform", "pmf"))
        super().__init__(**erasure)
        self.distribution = distribution
        self.low = check_int("low", low, 0)
        self.high = check_int("high", high, 0)
        if self.high < self.low:
            raise ValueError(f"the uniform delay needs low <= high, got low={low}, high={high}")
        if self.high > _MAX_DELAY:
            raise ValueError(f"high must be <= {_MAX_DELAY} slots, got {high}")
        if distribution != "uniform" and (low, high) != (0, 0):
            raise ValueError(
                f"low={low}, high={high} set the uniform delay; distribution={distribution!r}"
            )
        if distribution != "pmf" and pmf is not None:
            raise ValueError(f"pmf is for distribution='pmf', got distribution={distribution!r}")
        if distribution == "pmf" and pmf is None:
            raise ValueError("distribution='pmf' needs pmf, a list of probabilities")
        self.pmf = None if pmf is None else check_pmf("pmf", list(pmf))

    def build(
        self,
        num_envs,
        payload_shape,
        *,
        rates,
        check_finite=True,
        capacity=64,
        dtype=torch.float32,
        device=None,
        seed=None,
    ):
        parameters: dict[str, tuple[Range, bool]] = {}
        if self.distribution == "uniform":
            parameters = {
                "low": ((self.low, self.low), True),
                "high": ((self.high, self.high), True),
            }
        return DelayLine(
            num_envs,
            payload_shape,
            kind=self.distribution,
            pmf=self.pmf,
            **_slot_kwargs(
                rates,
                parameters=parameters,
                **self.shared(),
                check_finite=check_finite,
                dtype=dtype,
                device=device,
                seed=seed,
            ),
        )


class FixedDelay(NetworkModel):
    """A fixed delay of ``delay`` slots, or one drawn per env and episode.

    Every packet (Bernoulli ``p``; ``p = 1`` sends every measurement) arrives ``delay``
    slots after its generation, so with ``p = 1`` the received measurement is ``y(t - d)``
    (``y(0)`` before that): TorchRL's ``ObservationDelay`` and gymnasium's
    ``DelayObservation``.

    Keyword Args:
        delay: slots, an int ``>= 0``, or a ``[low, high]`` pair: uniform on
            ``{low, ..., high}`` per env and episode.
        loss, gilbert_elliott: the erasure channel (:class:`NetworkModel`).
    """

    name = "fixed_delay"
    shown = (*NetworkModel.shown, "delay")

    def __init__(self, *, delay: int | Sequence[int] = 1, **erasure) -> None:
        super().__init__(**erasure)
        self.delay = parameter_range("delay", delay, integer=True, high=_MAX_DELAY)

    def mean_age(self, p: float, q: float) -> float | None:
        """``mean delay + (1 - p) / p``: the newest generated packet is ``(1 - p)/p`` slots
        old on average (geometric), and it reaches the receiver ``delay`` slots later."""
        if not self.lossless:
            return None
        return (self.delay[0] + self.delay[1]) / 2 + (1 - p) / p

    def build(
        self,
        num_envs,
        payload_shape,
        *,
        rates,
        check_finite=True,
        capacity=64,
        dtype=torch.float32,
        device=None,
        seed=None,
    ):
        return DelayLine(
            num_envs,
            payload_shape,
            kind="fixed",
            **_slot_kwargs(
                rates,
                parameters={"delay": (self.delay, True)},
                **self.shared(),
                check_finite=check_finite,
                dtype=dtype,
                device=device,
                seed=seed,
            ),
        )


class PacketTrace(NetworkModel):
    """Replay of a measured per-packet log (``sent_at``, ``received_at`` in seconds).

    The slots that send a packet, its delay and its loss come from the trace
    (:mod:`laa_rl.network.traces`); ``p`` and ``q`` are unused. Each env plays the trace
    from its own random (seeded) offset, drawn at every reset, and wraps around.

    Keyword Args:
        path: the CSV file.
        dt: the slot length in seconds (the system's).
        loss, gilbert_elliott: an extra erasure channel (:class:`NetworkModel`).
    """

    name = "trace"
    shown = (*NetworkModel.shown, "path", "dt")

    def __init__(self, *, path: str, dt: float, **erasure) -> None:
        super().__init__(**erasure)
        self.path, self.dt = path, dt
        self._trace = load_packet_trace(path, dt)

    @property
    def merged_rows(self) -> int:
        """Rows merged into another row of their sent slot (one packet a slot)."""
        return self._trace.merged_rows

    def build(
        self,
        num_envs,
        payload_shape,
        *,
        rates,
        check_finite=True,
        capacity=64,
        dtype=torch.float32,
        device=None,
        seed=None,
    ):
        trace = (self._trace.sent, self._trace.delay, self._trace.lost)
        return DelayLine(
            num_envs,
            payload_shape,
            kind="trace",
            trace=trace,
            **_slot_kwargs(
                rates,
                **self.shared(),
                check_finite=check_finite,
                dtype=dtype,
                device=device,
                seed=seed,
            ),
        )


#: the models by config name
MODELS = {
    cls.name: cls
    for cls in (FCFS, LCFSPreemptive, Blocking, Replace, RandomDelay, FixedDelay, PacketTrace)
}


def is_simulator(value: object) -> bool:
    """``value`` is one of the simulators a model builds."""
    return isinstance(value, (FCFSQueue, SlotNetwork))
