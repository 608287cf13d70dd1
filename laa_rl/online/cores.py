"""The per-slot step of a wrapped estimator on flat tensors, with its recurrent state per
stream: what :class:`laa_rl.online.OnlineEstimator` drives.

Each core steps any subset of the streams by one slot: ``step(rows, y_tilde, age, received,
is_init) -> estimate`` on numpy arrays, with ``rows`` int64 [K] (``None``: every stream),
``y_tilde`` float64 [K, measurement_dim] (y~ of the slot), ``age`` float64 [K, 2] (slots,
state and control group), ``received`` and ``is_init`` bool [K] (``any_init``: whether any
``is_init`` is set); the estimate is float64 [K, target_dim].
The inputs are exactly those the age layer hands an estimator in the simulator
(``docs/architecture.md``), so a core computes what the estimator computes in a rollout.

* :class:`~laa_rl.online.fused.FusedLAACell`: the LAA's cell with its scalings folded into
  one gate matrix (the fast path, used for every LAA it covers);
* :class:`CellCore`: the LAA's cell as a function ``(prev, y~, age, h, c) -> (y^, h, c)``
  (:meth:`laa_rl.estimators.laa.LAA.step`, or the same step exported to a file,
  :mod:`laa_rl.online.export`); state ``prev``, ``h``, ``c`` per stream.
* :class:`ModuleCore`: any laa-rl estimator module (the filters, hold, dead reckoning) called
  on a one-slot tensordict; its tensordict state (the keys of its primer) per stream. A
  filter that keeps history in the module itself (the KF, the UKF: "one module instance
  serves one batch of envs, called once per slot in order") gets one copy of the module
  per stream (:func:`keeps_module_history`), whose module-side history is saved and
  restored through :mod:`laa_rl.online.history`.

:func:`make_core` picks the core of an estimator.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from laa_rl.estimators.base import next_key
from laa_rl.estimators.kalman import KalmanFilterEstimator
from laa_rl.estimators.ukf import UKFEstimator
from laa_rl.online.fused import FusedLAACell, fusable
from laa_rl.online.history import history_state, load_history_state, ring_entries

StepFn = Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


def _take(value: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
    return value if rows is None else value.index_select(0, rows)


def _put(dest: torch.Tensor, rows: torch.Tensor | None, value: torch.Tensor) -> None:
    if rows is None:
        dest.copy_(value)
    else:
        dest.index_copy_(0, rows, value.to(dest.dtype))


class CellCore:
    """The LAA's step as a function, its state ``(prev, h, c)`` per stream.

    Args:
        step_fn: ``(prev [K, D], y~ [K, M], age [K, 2], h [K, H], c [K, H]) -> (y^, h, c)``
            in ``dtype`` (the age is passed also when the model does not read it).
        num_streams, target_dim, hidden_size: sizes.
        carry_lstm_state: carry ``(h, c)`` across slots (the LAA's setting), else zeros.
        dtype: the model's float dtype (its weights').
    """

    def __init__(
        self,
        step_fn: StepFn,
        *,
        num_streams: int,
        target_dim: int,
        hidden_size: int,
        carry_lstm_state: bool,
        dtype: torch.dtype,
    ) -> None:
        self.step_fn = step_fn
        self.carry_lstm_state = bool(carry_lstm_state)
        self.dtype = dtype
        self.state = {
            "prev": torch.zeros(num_streams, target_dim, dtype=dtype),
            "h": torch.zeros(num_streams, hidden_size, dtype=dtype),
            "c": torch.zeros(num_streams, hidden_size, dtype=dtype),
        }
        self.target_dim = target_dim

    @torch.no_grad()
    def step(
        self,
        rows: np.ndarray | None,
        y_tilde: np.ndarray,
        age: np.ndarray,
        received: np.ndarray,
        is_init: np.ndarray,
        any_init: bool = True,
    ) -> np.ndarray:
        rows = None if rows is None else torch.from_numpy(rows)
        y = torch.from_numpy(y_tilde).to(self.dtype)
        age, is_init = torch.from_numpy(age), torch.from_numpy(is_init)
        prev = _take(self.state["prev"], rows)
        h, c = _take(self.state["h"], rows), _take(self.state["c"], rows)
        if any_init:  # restart as the LAA does: y^(-1) = y~(0), h = c = 0
            init = is_init[:, None]
            prev = torch.where(init, y[:, : self.target_dim], prev)
            h, c = h.masked_fill(init, 0.0), c.masked_fill(init, 0.0)
        if not self.carry_lstm_state:
            h, c = torch.zeros_like(h), torch.zeros_like(c)
        estimate, h, c = self.step_fn(prev, y, age.to(self.dtype), h, c)
        if rows is None:  # every stream: the new tensors are the state
            self.state.update(prev=estimate, h=h, c=c)
        else:
            _put(self.state["prev"], rows, estimate)
            _put(self.state["h"], rows, h)
            _put(self.state["c"], rows, c)
        return estimate.double().numpy()


def keeps_module_history(estimator: TensorDictModuleBase) -> bool:
    """Whether ``estimator`` keeps per-env history in the module, not in the tensordict:
    the KF (the known-control response ring; in every mode the bound on the slots since
    the anchor that sizes its power tables) and the UKF (its prior rings)."""
    return isinstance(estimator, (KalmanFilterEstimator, UKFEstimator))


class ModuleCore:
    """An estimator module stepped on one-slot tensordicts, its tensordict state per stream.

    Args:
        module: an estimator with the interface of ``docs/architecture.md``
            (``measurement_key``, ``age_key``, ``received_key``, ``is_init_key``, ``out_key``,
            ``make_tensordict_primer``).
        num_streams: number of streams.
    """

    def __init__(self, module: TensorDictModuleBase, *, num_streams: int) -> None:
        self.module = module
        self.per_stream = keeps_module_history(module)
        copies = range(num_streams) if self.per_stream else ()
        self.modules = [copy.deepcopy(module) for _ in copies]
        primer = module.make_tensordict_primer()
        self.state = {
            key: torch.zeros(num_streams, *spec.shape, dtype=spec.dtype)
            for key, spec in primer.primers.items(include_nested=True, leaves_only=True)
        }

    def history_state(self) -> dict[str, torch.Tensor]:
        """Every stream's module-side history (:mod:`laa_rl.online.history`), as
        ``"<stream>.<name>"`` entries (none unless :attr:`per_stream`)."""
        return {
            f"{i}.{key}": value
            for i, module in enumerate(self.modules)
            for key, value in history_state(module).items()
        }

    def ring_entries(self) -> set[str]:
        """The entries of :meth:`history_state` whose leading dim (a ring's capacity) may
        differ from this core's own."""
        rings = ring_entries(self.module)
        return {f"{i}.{name}" for i in range(len(self.modules)) for name in rings}

    def load_history_state(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore :meth:`history_state` (checked by the caller)."""
        for i, module in enumerate(self.modules):
            prefix = f"{i}."
            own = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            load_history_state(module, own)

    @torch.no_grad()
    def step(
        self,
        rows: np.ndarray | None,
        y_tilde: np.ndarray,
        age: np.ndarray,
        received: np.ndarray,
        is_init: np.ndarray,
        any_init: bool = True,
    ) -> np.ndarray:
        ids = range(y_tilde.shape[0]) if rows is None else rows.tolist()
        rows = None if rows is None else torch.from_numpy(rows)
        y_tilde, age = torch.from_numpy(y_tilde), torch.from_numpy(age)
        received, is_init = torch.from_numpy(received), torch.from_numpy(is_init)
        if not self.per_stream:
            return self._call(self.module, rows, y_tilde, age, received, is_init).numpy()
        out = [
            self._call(
                self.modules[stream],
                torch.tensor([stream]),
                y_tilde[i : i + 1],
                age[i : i + 1],
                received[i : i + 1],
                is_init[i : i + 1],
            )
            for i, stream in enumerate(ids)
        ]
        return torch.cat(out).numpy()

    def _call(self, module, rows, y_tilde, age, received, is_init) -> torch.Tensor:
        m = self.module
        td = TensorDict(
            {
                m.measurement_key: y_tilde,
                m.age_key: age,
                m.received_key: received[:, None],
                m.is_init_key: is_init[:, None],
            },
            batch_size=[y_tilde.shape[0]],
        )
        for key, value in self.state.items():
            td.set(key, _take(value, rows))
        td = module(td)
        for key, value in self.state.items():
            _put(value, rows, td.get(next_key(key)))
        return td.get(m.out_key).double()


def make_core(
    estimator: Any, *, num_streams: int, target_dim: int, description: str
) -> FusedLAACell | CellCore | ModuleCore:
    """The core that steps ``estimator`` for ``num_streams`` streams: an exported LAA step
    (its ``cell_step``) as a :class:`CellCore`; an LAA as the fused cell where
    :func:`~laa_rl.online.fused.fusable` covers it and it matches the LAA's step (else,
    with a warning naming ``description`` and why, its :meth:`~laa_rl.estimators.laa.LAA.step`
    as a :class:`CellCore`); any other estimator module as a :class:`ModuleCore`."""
    cell = getattr(estimator, "cell_step", None)  # an exported step
    if cell is None and hasattr(estimator, "step") and hasattr(estimator, "hidden_size"):
        if fusable(estimator) is None:  # the LAA, fused (checked against its step)
            try:
                fused = FusedLAACell(estimator, num_streams=num_streams)
                fused.check()
                return fused
            except (AttributeError, ValueError) as err:  # an LAA it does not know
                warnings.warn(
                    f"{description}: the fused LAA cell is not used ({err}); the online "
                    "estimator runs LAA.step (same estimates, slower)",
                    stacklevel=3,
                )
        cell = laa_cell(estimator)  # an LAA the fused cell does not cover
    if cell is None:
        return ModuleCore(estimator, num_streams=num_streams)
    dtype = estimator.dtype if hasattr(estimator, "dtype") else _weights_dtype(estimator)
    return CellCore(
        cell,
        num_streams=num_streams,
        target_dim=target_dim,
        hidden_size=int(estimator.hidden_size),
        carry_lstm_state=bool(estimator.carry_lstm_state),
        dtype=dtype,
    )


def laa_cell(laa: torch.nn.Module) -> StepFn:
    """The LAA's :meth:`~laa_rl.estimators.laa.LAA.step` as a :class:`CellCore`'s step,
    reading the age only if it is an input of the model."""
    use_age = bool(laa.use_age)

    def cell(prev, y_tilde, age, h, c):
        return laa.step(prev, y_tilde, age if use_age else None, h, c)

    return cell


def _weights_dtype(module: torch.nn.Module) -> torch.dtype:
    return next(module.parameters()).dtype
