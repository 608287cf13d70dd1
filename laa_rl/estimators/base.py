"""Shared plumbing for laa-rl estimators (the interface of ``docs/architecture.md``).

Every estimator is a :class:`tensordict.nn.TensorDictModuleBase` that, for slot ``t``,
reads at the root ``received_measurement`` (y~(t)), an age key (``"age"`` or
``"noisy_age"``, or any key an :class:`~laa_rl.transforms.AgeTransform` was told to write,
nested keys included; [*B, 2]: state group, control group), ``received`` and ``is_init``
(each key configurable), and writes its estimate y^(t) [*B, target_dim] to ``out_key``.
Its recurrent state lives in the tensordict under ``f"{out_key}_<name>"`` (for a nested
``out_key``, the last element gets the suffix): read at the root, written to
``("next", key)``, primed at reset by :meth:`EstimatorBase.make_tensordict_primer` (as
TorchRL's ``LSTMModule``).

Recurrent mode, as TorchRL's ``LSTMModule``: inside ``torchrl.modules.set_recurrent_mode
(True)`` (or with ``default_recurrent_mode=True``) calling the module runs the whole-sequence
path, :meth:`EstimatorBase.filter_sequence`, on a time-stacked ``[*B, T]`` tensordict; by
default (sequential mode) a call is one slot.

This module keeps the pieces every estimator needs small and in one place:

* :func:`state_key` -- the naming rule of state keys;
* :class:`StepInputs` / :meth:`EstimatorBase.read_inputs` -- the inputs of one slot, cast to
  the estimator's :attr:`~EstimatorBase.compute_dtype`, batch dims flattened to ``[N]``, with
  shape checks (``ValueError`` on bad dims); an estimator that does not read the age or the
  ``received`` flag (the LAA without age, any LAA) says so (:attr:`EstimatorBase.reads_age`,
  :attr:`EstimatorBase.reads_received`) and gets ``None`` there;
* :func:`require_input`, :func:`check_measurement`, :func:`check_age` -- the checks of
  the inputs (a ``KeyError`` naming an absent key, a ``ValueError`` naming a wrong size),
  which the LAA shares;
* :meth:`EstimatorBase.read_state` -- a state entry, zeros when the key is absent and every
  env is at ``is_init`` (so a bare ``module(env.reset())`` works without a primer);
* :func:`inferred_stamp` -- the stamp ``s = t - round(age)`` an estimator infers from the
  state-group age;
* :meth:`EstimatorBase.filter_sequence` -- the whole-sequence path: run over a time-stacked
  tensordict ``[*B, T]`` (what ``env.rollout`` returns, time last) and write the estimate of
  every slot. The default steps :meth:`_step` slot by slot on raw tensors; the filters
  override :meth:`_filter_sequence` with an exact batched algorithm
  (:mod:`laa_rl.estimators.packet_events`), which is what the evaluation uses.

Subclasses implement ``_step(inputs, state) -> (estimate, new_state, extras)`` on flat
``[N, ...]`` tensors; :meth:`EstimatorBase.forward` does the reading and writing.
Estimates are written in :attr:`EstimatorBase.compute_dtype` whatever the input dtype:
float64 for the filters and the simple estimators (cast downstream if needed), the weights'
dtype for the LAA.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules import recurrent_mode as torchrl_recurrent_mode

from laa_rl import keys


def state_key(out_key: NestedKey, name: str) -> NestedKey:
    """Tensordict key of the state entry ``name`` of the estimator writing ``out_key``
    (``f"{out_key}_{name}"``; for a nested key, its last element gets the suffix)."""
    if isinstance(out_key, tuple):
        return (*out_key[:-1], f"{out_key[-1]}_{name}")
    return f"{out_key}_{name}"


def check_key(name: str, key: object) -> NestedKey:
    """``key`` if it is a tensordict key (a non-empty str, or a tuple of them), else
    ``ValueError`` naming it."""
    parts = key if isinstance(key, tuple) else (key,)
    if not parts or not all(isinstance(p, str) and p for p in parts):
        raise ValueError(f"{name}={key!r} must be a non-empty str or a tuple of them")
    return key


def next_key(key: NestedKey) -> tuple[str, ...]:
    """``("next", *key)``: where a state key of the next slot is written."""
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


@dataclass
class StepInputs:
    """Inputs of one slot, flattened to ``N = prod(batch_size)`` envs; or of a sequence of
    ``T`` slots, with every field carrying a time dim after the env dim (``[N, T, ...]``).

    Attributes:
        measurement: y~(t) [N, measurement_dim] (state part first, then control), in the
            estimator's compute dtype.
        age: the age key, [N, 2] (state group, control group), in slots, in the compute
            dtype; ``None`` for an estimator that does not read it.
        received: bool [N], y~ was refreshed by a delivered packet in this slot; ``None``
            for an estimator that does not read it.
        is_init: bool [N], first slot of an episode (restart from y~(0), age 0).
    """

    measurement: torch.Tensor
    age: torch.Tensor | None
    received: torch.Tensor | None
    is_init: torch.Tensor

    def at(self, t: int) -> StepInputs:
        """The inputs of slot ``t`` of a sequence (views)."""
        return StepInputs(
            self.measurement[:, t],
            None if self.age is None else self.age[:, t],
            None if self.received is None else self.received[:, t],
            self.is_init[:, t],
        )


def inferred_stamp(slot: torch.Tensor, age: torch.Tensor) -> torch.Tensor:
    """Stamp ``s = t - round(age_state)`` (int64 [N]) inferred from the state-group age.

    With ``noisy_age`` the age is rounded to the nearest slot and clamped to ``>= 0``, so the
    measurement is placed at the wrong slot exactly as an estimator with a bad clock would
    place it; ``0 <= s <= t``: a noisy age larger than the time since the reset (a
    delay over-estimated early in an episode) places the measurement at the reset slot.
    """
    lag = torch.round(age[:, 0]).clamp_min(0).to(torch.int64)
    return slot - torch.minimum(lag, slot)


class EstimatorBase(TensorDictModuleBase):
    """Base of the estimators: key handling, input checks, primer, flat batched step.

    Args:
        measurement_dim: size of y (state part + control part); ``None``: not checked.
        target_dim: size of the estimate (the state part of y).
        age_key: the age key: ``"age"`` (true age), ``"noisy_age"``, or any (nested) key
            holding an age ``[*B, 2]``.
        out_key: key of the estimate; state keys are ``f"{out_key}_<name>"``.

    Keyword Args:
        measurement_key, received_key, is_init_key: the other inputs (defaults
            ``"received_measurement"``, ``"received"``, ``"is_init"``), for an age layer or
            an ``InitTracker`` with custom keys.
        default_recurrent_mode: the mode outside a ``torchrl.modules.set_recurrent_mode``
            context: ``True`` makes a call run :meth:`filter_sequence` (default False).
    """

    #: state entries: name -> (shape per env, dtype); set by subclasses (as a class
    #: attribute, or on the instance before ``super().__init__``). A dtype of ``None`` is
    #: the :attr:`compute_dtype` (the LAA's state follows its weights' dtype).
    state_specs: Mapping[str, tuple[tuple[int, ...], torch.dtype | None]] = {}
    #: extra root outputs (not state): name -> key suffix; written as ``f"{out_key}_<name>"``.
    extra_outputs: tuple[str, ...] = ()
    #: whether the age key is an input (False: not read, ``StepInputs.age`` is ``None``);
    #: set like :attr:`state_specs`
    reads_age: bool = True
    #: whether the ``received`` flag is an input (False: ``StepInputs.received`` is ``None``)
    reads_received: bool = True

    def __init__(
        self,
        measurement_dim: int | None,
        target_dim: int,
        age_key: NestedKey = keys.AGE,
        out_key: NestedKey = keys.ESTIMATE,
        *,
        measurement_key: NestedKey = keys.RECEIVED_MEASUREMENT,
        received_key: NestedKey = keys.RECEIVED,
        is_init_key: NestedKey = keys.IS_INIT,
        default_recurrent_mode: bool = False,
    ) -> None:
        super().__init__()
        self.age_key = check_key("age_key", age_key)
        self.out_key = check_key("out_key", out_key)
        self.measurement_key = check_key("measurement_key", measurement_key)
        self.received_key = check_key("received_key", received_key)
        self.is_init_key = check_key("is_init_key", is_init_key)
        self.measurement_dim = None if measurement_dim is None else int(measurement_dim)
        self.target_dim = int(target_dim)
        self._recurrent_mode = bool(default_recurrent_mode)
        state = [self.key(n) for n in self.state_specs]
        inputs = [measurement_key] + ([age_key] if self.reads_age else [])
        inputs += ([received_key] if self.reads_received else []) + [is_init_key]
        self.in_keys = [*inputs, *state]
        extras = [self.key(n) for n in self.extra_outputs]
        self.out_keys = [out_key, *extras, *[next_key(k) for k in state]]

    def key(self, name: str) -> NestedKey:
        """State/extra key ``f"{out_key}_{name}"``."""
        return state_key(self.out_key, name)

    @property
    def compute_dtype(self) -> torch.dtype:
        """The float dtype the inputs are cast to and the estimate is written in: float64
        (the filters); the LAA overrides it with its weights' dtype."""
        return torch.float64

    def state_layout(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """:attr:`state_specs` with each ``None`` dtype resolved to :attr:`compute_dtype`."""
        own = self.compute_dtype
        return {
            name: (shape, own if dtype is None else dtype)
            for name, (shape, dtype) in self.state_specs.items()
        }

    @property
    def recurrent_mode(self) -> bool:
        """True: a call runs :meth:`filter_sequence` (``torchrl.modules.set_recurrent_mode``
        decides, else ``default_recurrent_mode``), as TorchRL's ``LSTMModule``."""
        return resolve_recurrent_mode(self._recurrent_mode)

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The :class:`~torchrl.envs.TensorDictPrimer` that zero-fills the state at reset."""
        specs = {
            self.key(n): Unbounded(shape=shape, dtype=dtype)
            for n, (shape, dtype) in self.state_layout().items()
        }
        return TensorDictPrimer(specs, expand_specs=True)

    # --- reading ---------------------------------------------------------------------
    def read_inputs(self, td: TensorDictBase, time_dim: bool = False) -> StepInputs:
        """Read and check the inputs of one slot (:attr:`compute_dtype`, flat ``[N, ...]``);
        with ``time_dim=True`` the last batch dim of ``td`` is time: ``[N, T, ...]``."""
        meas = self._require(td, self.measurement_key)
        check_measurement(meas, self.measurement_key, self.measurement_dim, self.target_dim)
        age = None
        if self.reads_age:
            age = self._require(td, self.age_key)
            check_age(age, self.age_key)
        lead = (td.batch_size.numel(),)
        if time_dim:
            check_time_dim(td)
            lead = (td.batch_size[:-1].numel(), td.batch_size[-1])
        received = self._require(td, self.received_key) if self.reads_received else None
        is_init = self._require(td, self.is_init_key)
        if td.batch_dims != len(lead):  # flatten (views where possible); [N] batches skip this
            meas = meas.reshape(*lead, -1)
            age = None if age is None else age.reshape(*lead, 2)
        dtype = self.compute_dtype
        return StepInputs(
            measurement=_as(meas, dtype),
            age=None if age is None else _as(age, dtype),
            received=None if received is None else _as(received.reshape(lead), torch.bool),
            is_init=_as(is_init.reshape(lead), torch.bool),
        )

    def read_state(self, td: TensorDictBase, inputs: StepInputs) -> dict[str, torch.Tensor]:
        """State entries as flat ``[N, *shape]`` tensors; zeros if absent and all ``is_init``."""
        n = inputs.is_init.shape[0]
        out = {}
        for name, (shape, dtype) in self.state_layout().items():
            val = td.get(self.key(name), None)
            if val is None:
                if not bool(inputs.is_init.all()):
                    raise ValueError(
                        f"state key {self.key(name)!r} missing outside is_init; add "
                        "estimator.make_tensordict_primer() to the env"
                    )
                val = torch.zeros((n, *shape), dtype=dtype, device=inputs.measurement.device)
            if val.dim() != 1 + len(shape):
                val = val.reshape(n, *shape)
            out[name] = _as(val, dtype)
        return out

    def _require(self, td: TensorDictBase, key: NestedKey) -> torch.Tensor:
        return require_input(td, key, type(self).__name__)

    # --- one slot ----------------------------------------------------------------------
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Read the slot's inputs and state, run :meth:`_step`, write estimate and state.

        In recurrent mode (:attr:`recurrent_mode`), :meth:`filter_sequence` instead."""
        if self.recurrent_mode:
            return self.filter_sequence(td)
        inputs = self.read_inputs(td)
        state = self.read_state(td, inputs)
        estimate, new_state, extras = self._step(inputs, state)
        bshape = td.batch_size
        flat = td.batch_dims == 1

        def shaped(val: torch.Tensor) -> torch.Tensor:
            return val if flat else val.reshape(*bshape, *val.shape[1:])

        td.set(self.out_key, shaped(estimate))
        for name, val in extras.items():
            td.set(self.key(name), shaped(val))
        for name, val in new_state.items():
            td.set(next_key(self.key(name)), shaped(val))
        return td

    def _step(
        self, inputs: StepInputs, state: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """One slot: ``(estimate, new_state, extras)``; every estimator defines it."""
        raise NotImplementedError(f"{type(self).__name__} does not define _step")

    # --- a whole sequence ---------------------------------------------------------------
    #: True where :meth:`_filter_sequence` is a batched algorithm faster than stepping
    #: (the evaluation then runs the estimator after the rollout, on its recorded inputs)
    fast_sequence: bool = False

    def filter_sequence(self, td: TensorDictBase) -> TensorDictBase:
        """Estimate every slot of a time-stacked tensordict ``[*B, T]`` (time last, as
        ``env.rollout`` returns it; root keys are the slot's inputs) into ``out_key``
        ``[*B, T, target_dim]`` (:attr:`compute_dtype`). Each ``[*B]`` row is one env from
        its first slot, which must be ``is_init``; the result equals calling the module slot
        by slot. Only the estimate is written (no recurrent state, no extra outputs such as a
        covariance).
        """
        inputs = self.read_inputs(td, time_dim=True)
        if not bool(inputs.is_init[:, 0].all()):
            raise ValueError(f"filter_sequence needs {self.is_init_key} at slot 0 of every env")
        estimate = self._filter_sequence(inputs)
        td.set(self.out_key, estimate.reshape(*td.batch_size, -1))
        return td

    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        """Estimates ``[N, T, target_dim]`` of a sequence; by default :meth:`_step` slot by
        slot (state starts at zeros, as at a reset)."""
        n, t_len = inputs.is_init.shape
        out = inputs.measurement.new_empty(n, t_len, self.target_dim)
        state = {
            name: torch.zeros((n, *shape), dtype=dtype, device=out.device)
            for name, (shape, dtype) in self.state_layout().items()
        }
        for t in range(t_len):
            out[:, t], state, _ = self._step(inputs.at(t), state)
        return out


def require_input(td: TensorDictBase, key: NestedKey, owner: str) -> torch.Tensor:
    """``td[key]``, or a ``KeyError`` naming the key, the estimator ``owner`` and the fix."""
    value = td.get(key, None)
    if value is None:
        raise KeyError(
            f"{owner} reads {key!r}, absent from the tensordict; pass the keys the age "
            "layer writes (measurement_key, age_key, received_key, is_init_key)"
        )
    return value


def check_measurement(
    measurement: torch.Tensor, key: NestedKey, measurement_dim: int | None, target_dim: int
) -> None:
    """``ValueError`` unless ``measurement``'s last dim is ``measurement_dim`` (``None``:
    any) and holds the ``target_dim`` estimated components (another system's rollout)."""
    size = measurement.shape[-1] if measurement.ndim else 1
    if measurement_dim is not None and size != measurement_dim:
        raise ValueError(
            f"{key} has last dim {size}; this estimator needs measurement_dim={measurement_dim}"
        )
    if size < target_dim:
        raise ValueError(f"{key} has last dim {size} < target_dim={target_dim}")


def check_age(age: torch.Tensor, key: NestedKey) -> None:
    """``ValueError`` unless ``age`` has the age layer's last dim of 2 (state, control)."""
    size = age.shape[-1] if age.ndim else 1
    if size != 2:
        raise ValueError(f"{key} has last dim {size}; expected 2 (state group, control group)")


def resolve_recurrent_mode(default: bool) -> bool:
    """The mode of a call: ``torchrl.modules.set_recurrent_mode`` when one is active, else
    the module's ``default`` (as TorchRL's ``LSTMModule`` decides it)."""
    mode = torchrl_recurrent_mode()
    return default if mode is None else bool(mode)


def check_time_dim(td: TensorDictBase) -> None:
    """``ValueError`` unless ``td`` has a time dim: batch ``[*B, T]`` with ``B`` non-empty,
    or a single ``[T]`` whose dim is named ``"time"`` (as ``env.rollout`` names it)."""
    if td.batch_dims >= 2:
        return
    names = td.names if td.batch_dims == 1 else []
    if td.batch_dims == 1 and names[-1] == "time":
        return
    raise ValueError(
        f"a whole sequence needs a time dim, got batch_size {list(td.batch_size)} "
        f"(names {names}): pass a [*B, T] tensordict (time last, as env.rollout returns it); "
        "a single env's [T] rollout must have its dim named 'time' (td.refine_names('time'))"
    )


def _as(val: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``val.to(dtype)``, skipping the call (a fixed cost per slot) when it is a no-op."""
    return val if val.dtype == dtype else val.to(dtype)


def where_rows(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a`` where ``mask`` [N] else ``b``, broadcasting the mask over trailing dims."""
    return torch.where(mask.reshape(-1, *([1] * (a.dim() - 1))), a, b)
