"""What every batched network simulator shares: its envs, payloads, rates and generator.

:class:`BatchedNetwork` is the base of :class:`~laa_rl.network.FCFSQueue` and of the
slot-by-slot simulators (:class:`~laa_rl.network.simulator.SlotNetwork`): ``N`` envs with a
payload shape and dtype on one device, the arrival and service probabilities ``[p; q]`` per
env (fixed, or drawn per episode: :mod:`laa_rl.network.rates`), the network's own
``torch.Generator`` (:mod:`laa_rl.network.seeding`), the check of each slot's payload, and
the state's copy, save and move. Pure torch.

Where the state lives
---------------------
A network is an ``nn.Module`` (a transform holds it as a submodule), so ``copy.deepcopy``
(:meth:`BatchedNetwork.clone`), ``.to()`` and ``state_dict()`` / ``load_state_dict()`` come
from torch:

* its non-tensor settings are its constructor's arguments (:attr:`BatchedNetwork.settings`),
  from which it is rebuilt;
* its state (tensors, counters, the pending block of draws) is the attributes each class
  names in ``_SAVED``, saved with the generator's state in the module's extra state
  (``get_extra_state``: any shape, so a ring that grew loads as it is);
* the state's tensors are plain attributes, not registered buffers: a step reads and
  replaces them many times a slot, and ``nn.Module``'s attribute hooks for buffers cost
  1.3-2x of a step (``benchmarks/README.md``). ``.to()`` reaches them through one
  non-persistent buffer, a marker that every conversion replaces: the next use of the
  network (a step, a reset, a save, its generator) sees the new marker and converts the
  tensors named in ``_SAVED`` and ``_MOVED`` likewise (on a new device the generator is
  rebuilt there, seeded from the old one).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar, NamedTuple

import torch
from torch import nn

from laa_rl.checks import all_finite, check_choice, check_int
from laa_rl.network.rates import check_varying_ranges, draw_varying_rates, per_env_rate
from laa_rl.network.seeding import seed_from_global_rng
from laa_rl.network.theory import check_stable

__all__ = ["MODES", "BatchedNetwork", "Delivery"]

MODES = ("fixed", "varying")


class Delivery(NamedTuple):
    """What one slot delivers, per env.

    Attributes:
        delivered: bool ``[N]``, a packet completed service in this slot.
        payload: ``[N, *payload_shape]``, its payload (zeros where nothing was delivered).
        stamp: int64 ``[N]``, its generation slot (``-1`` where nothing was delivered).
    """

    delivered: torch.Tensor
    payload: torch.Tensor
    stamp: torch.Tensor


class BatchedNetwork(nn.Module):
    """``N`` networks' shared settings (the module docstring).

    Args:
        num_envs: ``N``.
        payload_shape: shape of one packet's payload.
        p, q: arrival and service probabilities per slot in ``(0, 1]``, float or ``N``
            entries (fixed mode).
        mode: ``"fixed"`` or ``"varying"`` (``p``, ``q`` drawn per env at every reset).
        q_range, p_low: the varying-mode ranges (:mod:`laa_rl.network.rates`).
        stable_check: refuse ``p >= q`` (fixed mode; a buffer that can grow without bound).
        check_finite: refuse a payload holding NaN/inf (one host sync per step).
        dtype: dtype of the payload storage (``p`` and ``q`` are float32).
        device: device of every tensor and of the generator.
        seed: seed of the generator (``None``: drawn from torch's global RNG, so
            ``torch.manual_seed`` still makes runs reproducible).
    """

    #: the state attributes: saved, restored and converted by ``.to()`` (a subclass adds
    #: its own); tensors, or ints, bools, ``None`` and tuples, lists, dicts of them
    _SAVED: ClassVar[tuple[str, ...]] = ("_pq",)
    #: tensors the constructor derives from the settings: converted by ``.to()``, not saved
    _MOVED: ClassVar[tuple[str, ...]] = ()
    #: the state attributes that hold payloads (their dtype follows ``.to(dtype)``); the
    #: first is the storage whose dtype is the network's
    _PAYLOADS: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self,
        num_envs: int,
        payload_shape: Sequence[int],
        p: float | torch.Tensor,
        q: float | torch.Tensor,
        *,
        mode: str,
        q_range: tuple[float, float],
        p_low: float,
        stable_check: bool,
        check_finite: bool,
        dtype: torch.dtype,
        device: torch.device | str | None,
        seed: int | None,
    ) -> None:
        check_int("num_envs", num_envs, 1)
        check_choice("mode", mode, MODES)
        super().__init__()
        self.num_envs = num_envs
        self.payload_shape = torch.Size(payload_shape)
        self._batch_payload_shape = torch.Size((num_envs, *payload_shape))
        self.mode, self.check_finite, self._dtype = mode, check_finite, dtype
        self._device = torch.device(device) if device is not None else torch.device("cpu")
        # the subclass's constructor arguments: these shared ones here, a subclass adds its
        # own (stable_check is not one: a subclass may take it in another form)
        self.settings: dict[str, Any] = dict(
            num_envs=num_envs,
            payload_shape=tuple(payload_shape),
            p=p,
            q=q,
            mode=mode,
            q_range=q_range,
            p_low=p_low,
            check_finite=check_finite,
            dtype=dtype,
            device=self._device,
        )
        self._log_q_range, self._log_p_low = check_varying_ranges(q_range, p_low)
        # every .to() / .double() ... replaces this buffer (and nothing else of the network's):
        # the sign, read once a step, that the plain state attributes must follow
        self.register_buffer("_marker", torch.zeros((), device=self._device), persistent=False)
        self._marker_seen = self._marker
        self._generator = torch.Generator(device=self._device)
        self.manual_seed(seed)
        if mode == "fixed":
            p = per_env_rate("p", p, num_envs, self.device)
            q = per_env_rate("q", q, num_envs, self.device)
            if stable_check:
                check_stable(p, q)
            self._pq = torch.stack([p, q])
        else:
            self._pq = torch.empty(2, num_envs, dtype=torch.float32, device=self.device)

    # ------------------------------------------------------------------ what it shows
    # (each of these first follows a .to() made since the network's last use)
    @property
    def dtype(self) -> torch.dtype:
        """The payload storage's dtype."""
        self._follow_conversion()
        return self._dtype

    @property
    def device(self) -> torch.device:
        """The device of every tensor and of the generator."""
        self._follow_conversion()
        return self._device

    @property
    def generator(self) -> torch.Generator:
        """The network's own ``torch.Generator`` (every draw of the network)."""
        self._follow_conversion()
        return self._generator

    @generator.setter
    def generator(self, generator: torch.Generator) -> None:
        self._generator = generator

    @property
    def p(self) -> torch.Tensor:
        """float32 ``[N]``: arrival probability per slot (this episode's, in varying mode)."""
        return self._pq[0]

    @property
    def q(self) -> torch.Tensor:
        """float32 ``[N]``: service success probability per slot (this episode's)."""
        return self._pq[1]

    @property
    def probabilities(self) -> torch.Tensor:
        """float32 ``[2, N]``: ``[p; q]`` (a new tensor at every reset; do not modify)."""
        return self._pq

    # ---------------------------------------------------------------------- seeding
    def manual_seed(self, seed: int | None) -> None:
        """Re-seed the generator (``None``: a seed from torch's global RNG); the draws still
        pending in the current block are discarded, so the stream restarts."""
        self.generator.manual_seed(seed_from_global_rng() if seed is None else int(seed))
        self._discard_block()

    def _discard_block(self) -> None:
        """Forget the random numbers drawn ahead (a subclass's block of draws)."""

    def _draw_rates(self) -> torch.Tensor:
        """``[p; q]``, ``[2, N]``: this episode's probabilities (varying mode)."""
        return draw_varying_rates(
            self.num_envs, self._log_q_range, self._log_p_low, self.generator, self.device
        )

    # ------------------------------------------------------------------------ step
    def _checked_payload(self, payload: torch.Tensor) -> torch.Tensor:
        """``payload`` in the storage dtype, after the checks of a step.

        Raises:
            ValueError: ``payload`` of the wrong shape, or (``check_finite``) non-finite.
        """
        if self._marker is not self._marker_seen:  # (one buffer read a step)
            self._follow_conversion()
        if payload.shape != self._batch_payload_shape:
            expected = tuple(self._batch_payload_shape)
            raise ValueError(f"payload must have shape {expected}, got {tuple(payload.shape)}")
        if self.check_finite and not all_finite(payload):
            raise ValueError(
                "a non-finite (NaN/inf) measurement reached the network; check the system, "
                "or pass check_finite=False to skip this check"
            )
        return payload if payload.dtype == self._dtype else payload.to(self._dtype)

    # -------------------------------------------------------------- state management
    # A step replaces its state attributes many times a slot, and nn.Module.__setattr__
    # (which looks for parameters, buffers and submodules) costs about a torch op each: every
    # attribute of a network is a plain one, set as on any object. Its one buffer (the
    # marker) and an UnboundedFCFS's queue are registered explicitly.
    __setattr__ = object.__setattr__

    def get_extra_state(self) -> dict[str, Any]:
        """The state (module docstring): ``{"settings", "state", "generator"}``, copied."""
        self._follow_conversion()
        return {
            "settings": dict(self.settings),
            "state": {name: _map(torch.clone, self._saved(name)) for name in self._SAVED},
            "generator": self.generator.get_state(),
        }

    def set_extra_state(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`get_extra_state` (tensors moved to this network's device)."""
        self._follow_conversion()
        device = self.device
        for name in self._SAVED:
            setattr(self, name, _map(lambda t: t.to(device, copy=True), state["state"][name]))
        self.generator.set_state(state["generator"])
        self._dtype = self._payload_dtype()
        self._loaded()

    def _saved(self, name: str) -> Any:
        """The value of state attribute ``name`` as saved (a subclass may settle it first)."""
        return getattr(self, name)

    def _loaded(self) -> None:  # noqa: B027 (an optional hook, empty by default)
        """What a subclass derives again after its state was restored (nothing here)."""

    def _payload_dtype(self) -> torch.dtype:
        """The dtype of the payload storage: the first of ``_PAYLOADS``."""
        return getattr(self, self._PAYLOADS[0]).dtype

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> BatchedNetwork:
        """The network saved by ``state_dict()``, rebuilt from its settings and loaded."""
        network = cls(**state["_extra_state"]["settings"], seed=0)  # (its state is loaded)
        network.load_state_dict(state)
        return network

    def clone(self) -> BatchedNetwork:  # (nn.Module has no clone)
        """An independent copy: same packets, slots, counters and generator state."""
        self._follow_conversion()
        return copy.deepcopy(self)

    def _follow_conversion(self) -> None:
        """Convert the plain state as a ``.to()`` since the last call converted the marker
        buffer (module docstring); nothing if none did (one identity check)."""
        marker, seen = self._marker, self._marker_seen
        if marker is seen:
            return
        self._marker_seen = marker
        self._convert(marker.device, marker.dtype if marker.dtype != seen.dtype else None)

    def _convert(self, device: torch.device, dtype: torch.dtype | None) -> None:
        """Move the state and the derived tensors to ``device``; a float ``dtype`` (``None``:
        unchanged) becomes the payloads' (``p``, ``q`` and the uniforms stay float32). On a
        new device the generator is rebuilt there, seeded from the old one (the draws then
        differ from those the old device would have made), and the pending block of draws
        is dropped."""

        def payload(tensor: torch.Tensor) -> torch.Tensor:  # (as nn.Module.to converts)
            return tensor.to(device, dtype if tensor.is_floating_point() else None)

        def move(tensor: torch.Tensor) -> torch.Tensor:
            return tensor.to(device)

        for name in (*self._SAVED, *self._MOVED):
            convert = payload if name in self._PAYLOADS else move
            setattr(self, name, _map(convert, getattr(self, name)))
        self._dtype = self._payload_dtype()
        self.settings.update(dtype=self._dtype, device=device)
        if device != self._device:
            seed = seed_from_global_rng(self._generator)
            self._device, self._generator = device, torch.Generator(device=device)
            self._generator.manual_seed(seed)
            self._discard_block()


def _map(fn: Callable[[torch.Tensor], torch.Tensor], value: Any) -> Any:
    """``fn`` applied to every tensor of ``value`` (tensors, or tuples, lists and dicts of
    them; anything else is returned as it is)."""
    if isinstance(value, torch.Tensor):
        return fn(value)
    if isinstance(value, dict):
        return {k: _map(fn, v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return type(value)(_map(fn, v) for v in value)
    return value
