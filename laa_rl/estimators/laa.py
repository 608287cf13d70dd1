"""LAA: the paper's LSTM-based approximation architecture (section IV) as a TensorDict module.

The network and the estimator
-----------------------------
The network is a plain ``nn.Module`` on tensors, :class:`~laa_rl.estimators.laa_net.LAANet`
(the input features ``phi``, the LSTM cell, FC1/FC2, the output map ``psi`` and the scale
buffers), and :class:`LAA` wraps it as an estimator, on the same
:class:`~laa_rl.estimators.base.EstimatorBase` as the filters (the keys, the primer, the
recurrent mode, the preconditions of ``filter_sequence`` and the dtype rule are the base's),
as ``tensordict.nn.TensorDictModule`` wraps a module. The LAA adds what is its own: the
restart at ``is_init``, the fed-back estimate and ``(h, c)`` as recurrent state, and a
whole-sequence loop on plain tensors. Its weights are ``net.*`` in the ``state_dict``
(checkpoints written before the split, with the same names unprefixed, load unchanged).

Architecture (paper, section IV)
--------------------------------
At slot ``t`` the network reads ``I(t) = [y^(t-1), y~(t), Delta(t)]`` (previous estimate, last
received measurement, its per-group age) and computes::

    h(t), c(t) = LSTMCell(phi(I(t)), (h(t-1), c(t-1)))      hidden size 64
    o(t)       = ReLU(W_FC1 h(t) + b_FC1)                    FC1, 64 units
    y^(t)      = psi(W_FC2 o(t) + b_FC2)                     FC2, linear, target_dim outputs

``|I(t)| = target_dim + measurement_dim + 2`` (12 -> 4 for the linear vehicle, 9 -> 3 for the
cartpole; 10 and 7 with ``use_age=False``). The parameter count is
``4 (n_in 64 + 64 64 + 2 64) + (64 64 + 64) + (64 n_out + n_out)`` (``torch.nn.LSTMCell`` keeps
both biases, as the paper's gate count does).

Input scaling ``phi`` and output map ``psi``
--------------------------------------------
``parameterisation="raw"`` is the paper's form: ``phi`` is the identity and ``psi`` too, so the
network sees positions of +-1000 m, unwrapped angles and ages of hundreds of slots as they are.

``parameterisation="relative"`` (the default) keeps the same input and output sizes but
re-expresses them around the last received measurement ``s~(t) = y~(t)[:target_dim]``:

* ``(y^(t-1) - s~(t)) / delta_scale``: the previous estimate as an increment over ``s~(t)``;
* ``wrap(y~(t)) / feature_scale``: the received measurement, angles (``angle_components``)
  wrapped to [-pi, pi), each component divided by its physical range; components listed in
  ``invariant_components`` (the vehicle's positions) are zeroed here and enter only through
  the increment. The dynamics do not depend on them (away from the walls), and an absolute
  position lets the net recognise, and memorise, individual training episodes (see
  ``docs/training.md`` for the measured effect);
* ``Delta / age_scale`` (``age_transform="scale"``, default, ``age_scale`` = 100 slots), or
  ``sign(Delta) log1p(|Delta|)`` (``"log1p"``), or the raw age (``"none"``);
* the output is an increment: ``y^(t) = s~(t) + delta_scale * o(t)``. FC2 starts near zero, so
  an untrained LAA starts as the hold estimator ``y^(t) = s~(t)``.

``delta_scale`` (per target component, in its units) defaults to the standard deviation of
``y(t) - s~(t)`` on a warm-up rollout (:meth:`LAA.fit_scaling`); ``feature_scale`` to the
root-mean-square of the wrapped measurement on it, unless given. Both are buffers, saved in
the ``state_dict``.

The hold error by age
---------------------
:meth:`LAA.fit_scaling` also fits ``sigma_c(Delta)``, the hold estimator's root-mean-square
error at each state-group age (:mod:`laa_rl.estimators.laa_scaling`). With
``increment_scale="age"`` the output increment is scaled by it,
``y^(t) = s~(t) + sigma(Delta(t)) * o(t)`` (``"constant"``: by ``delta_scale``); the
age-balanced training loss (``train.loss_weighting=hold``, :mod:`laa_rl.losses`) divides each
squared error by ``sigma_c(Delta)^2``.

Recurrent state and resets
--------------------------
The state lives in the tensordict (read at the root, written to ``("next", key)``), named after
``out_key``: ``f"{out_key}_prev"`` (y^(t-1), [*B, target_dim]), ``f"{out_key}_h"`` and
``f"{out_key}_c"`` ([*B, 1, hidden], torchrl ``LSTMModule``'s layout with one layer).
:meth:`LAA.make_tensordict_primer` gives the primer. Where ``is_init`` is set (slot 0 of an
episode) the module restarts: ``h = c = 0`` and ``y^(-1) := y~(0)[:target_dim]``, the state part
of the initial measurement (age 0), so the first increment input is zero.

With ``carry_lstm_state=False`` the incoming ``(h, c)`` is ignored and zero at every slot: the
LSTM then acts as a gated feed-forward net whose only recurrence is the fed-back estimate. This
is the consistent test-time counterpart of replaying Algorithm 1's single transitions without
any stored state (``train.replay_state=zero``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from laa_rl import keys
from laa_rl.estimators.base import EstimatorBase, StepInputs, check_age, require_input
from laa_rl.estimators.laa_net import (
    AGE_TRANSFORMS,
    INCREMENT_SCALES,
    NUM_AGE_GROUPS,
    PARAMETERISATIONS,
    LAANet,
)
from laa_rl.estimators.laa_scaling import (
    AGE_GRID_SIZE,
    AGE_GRID_STEP,
    MIN_GRID_SAMPLES,
    fit_hold_error,
    wrap_angle,
)

__all__ = [
    "AGE_GRID_SIZE",
    "AGE_GRID_STEP",
    "AGE_TRANSFORMS",
    "INCREMENT_SCALES",
    "LAA",
    "LAANet",
    "MIN_GRID_SAMPLES",
    "NUM_AGE_GROUPS",
    "PARAMETERISATIONS",
    "fit_hold_error",
    "laa_parameter_count",
    "wrap_angle",
]

State = dict[str, torch.Tensor]


def laa_parameter_count(input_size: int, output_size: int, hidden_size: int = 64) -> int:
    """Closed-form parameter count of an LAA (LSTM cell with two biases, FC1, FC2)."""
    lstm = 4 * (input_size * hidden_size + hidden_size * hidden_size + 2 * hidden_size)
    fc1 = hidden_size * hidden_size + hidden_size
    fc2 = hidden_size * output_size + output_size
    return lstm + fc1 + fc2


def _of_net(name: str, doc: str) -> property:
    """A read-only attribute of the LAA that is its network's ``name``."""
    return property(lambda self: getattr(self.net, name), doc=doc)


def nest_network_keys(
    module: LAA, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any
) -> None:
    """Load-state-dict pre-hook: a ``state_dict`` of an LAA from before the network split
    (``lstm.weight_ih``, ``feature_scale``, ... at the LAA's level) gets its entries moved
    under ``net.``, where the network keeps them now; a current one is left alone."""
    for name in module.net.state_dict():
        old, new = prefix + name, f"{prefix}net.{name}"
        if old in state_dict and new not in state_dict:
            state_dict[new] = state_dict.pop(old)


class LAA(EstimatorBase):
    """The paper's LSTM estimator, online inside ``env.rollout`` or a collector.

    Args:
        measurement_dim: size of ``y(t)`` (6 linear vehicle, 4 cartpole).
        target_dim: number of estimated components, the first ``target_dim`` of ``y(t)``.
        use_age: feed ``Delta(t)`` (2 entries: state and control group). ``False`` is the
            paper's No-Age ablation (the age key is then not read).
        age_key: ``"age"`` (true) or ``"noisy_age"``; can be changed after training.
        out_key: where ``y^(t)`` goes; the recurrent keys are named after it.
        hidden_size: LSTM and FC1 width (64 in the paper).
        parameterisation: ``"relative"`` (default) or ``"raw"`` (paper), see the module doc.
        feature_scale: per-measurement-component range for the relative form (units of y);
            ``None`` fits it in :meth:`fit_scaling`.
        delta_scale: per-target-component increment scale; ``None`` fits it.
        angle_components: measurement indices that are angles in radians (wrapped).
        invariant_components: measurement indices whose absolute value the relative form does
            not feed (their slot of ``y~`` is zero): the vehicle's positions, under which the
            dynamics are translation-invariant away from the walls.
        age_transform: ``"scale"`` (``Delta / age_scale``), ``"log1p"`` or ``"none"``.
        age_scale: divisor for ``age_transform="scale"``, in slots.
        carry_lstm_state: carry ``(h, c)`` across slots (else zero every slot).
        increment_scale: ``"constant"`` (``delta_scale``) or ``"age"`` (the fitted hold
            error at the state-group age, see the module doc; needs ``use_age`` and the
            ``relative`` form).
        measurement_key, is_init_key: the age layer's ``y~(t)`` and the episode-start flag
            (any nested key, as :class:`~laa_rl.estimators.base.EstimatorBase` takes them;
            the LAA does not read ``received``).
        default_recurrent_mode: the mode outside ``torchrl.modules.set_recurrent_mode``:
            ``True`` makes a call run :meth:`filter_sequence` on a ``[*B, T]`` tensordict,
            as TorchRL's ``LSTMModule`` does in recurrent mode.

    The network is :attr:`net` (an :class:`~laa_rl.estimators.laa_net.LAANet`); its sizes,
    settings, layers and scales read through the LAA too (``laa.lstm``, ``laa.delta_scale``,
    ``laa.features(...)``, ...).

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictSequential
        >>> from torchrl.envs.utils import RandomPolicy
        >>> from laa_rl.envs import make_env
        >>> from laa_rl.estimators import LAA
        >>> env = make_env(
        ...     {"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.3, "q": 0.5}, {},
        ...     num_envs=2, seed=0,
        ... )
        >>> _ = torch.manual_seed(0)
        >>> laa = LAA(6, 4, invariant_components=[0, 1])  # y = [p, v, u]: estimate p, v
        >>> warmup = env.rollout(50, RandomPolicy(env.action_spec), break_when_any_done=False)
        >>> laa.fit_scaling(warmup)  # the input and increment scales of the relative form
        >>> laa.scaling_fitted
        True

        Online, the LAA steps inside the rollout (its state primed at reset):

        >>> env.append_transform(laa.make_tensordict_primer())
        TransformedEnv(...)
        >>> policy = TensorDictSequential(laa, RandomPolicy(env.action_spec))
        >>> with torch.no_grad():
        ...     online = env.rollout(20, policy, break_when_any_done=False)
        >>> online["estimate"].shape, online["next", "estimate_h"].shape
        (torch.Size([2, 20, 4]), torch.Size([2, 20, 1, 64]))

        After the rollout, ``filter_sequence`` runs every slot at once: the same estimates.

        >>> with torch.no_grad():
        ...     again = laa.filter_sequence(online.exclude("estimate"))["estimate"]
        >>> torch.testing.assert_close(again, online["estimate"])

        Untrained, it starts as the hold estimator (its output is an increment of ~0):

        >>> hold = online["received_measurement"][..., :4]
        >>> bool((again - hold).abs().max() < 0.1 * hold.abs().max())
        True
    """

    #: the evaluation runs the LAA after the rollout, on its recorded inputs
    fast_sequence = True
    #: the LAA does not read the ``received`` flag: a fresh y~ shows in the age
    reads_received = False

    def __init__(
        self,
        measurement_dim: int,
        target_dim: int,
        *,
        use_age: bool = True,
        age_key: NestedKey = keys.AGE,
        out_key: NestedKey = keys.ESTIMATE,
        hidden_size: int = 64,
        parameterisation: str = "relative",
        feature_scale: Sequence[float] | None = None,
        delta_scale: Sequence[float] | None = None,
        angle_components: Sequence[int] = (),
        invariant_components: Sequence[int] = (),
        age_transform: str = "scale",
        age_scale: float = 100.0,
        carry_lstm_state: bool = True,
        increment_scale: str = "constant",
        measurement_key: NestedKey = keys.RECEIVED_MEASUREMENT,
        is_init_key: NestedKey = keys.IS_INIT,
        default_recurrent_mode: bool = False,
    ) -> None:
        self.init_kwargs = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        # the state: y^(t-1) and the cell's (h, c) in TorchRL LSTMModule's one-layer layout,
        # in the weights' dtype
        hidden = (1, int(hidden_size))
        self.state_specs = {"prev": ((int(target_dim),), None), "h": (hidden, None)}
        self.state_specs["c"] = (hidden, None)
        self.reads_age = bool(use_age)
        super().__init__(
            measurement_dim,
            target_dim,
            age_key,
            out_key,
            measurement_key=measurement_key,
            is_init_key=is_init_key,
            default_recurrent_mode=default_recurrent_mode,
        )
        self.carry_lstm_state = bool(carry_lstm_state)
        self.net = self.build_net(
            measurement_dim,
            target_dim,
            use_age=use_age,
            hidden_size=hidden_size,
            parameterisation=parameterisation,
            feature_scale=feature_scale,
            delta_scale=delta_scale,
            angle_components=angle_components,
            invariant_components=invariant_components,
            age_transform=age_transform,
            age_scale=age_scale,
            increment_scale=increment_scale,
        )
        self.register_load_state_dict_pre_hook(nest_network_keys)

    def build_net(self, measurement_dim: int, target_dim: int, **settings: Any) -> LAANet:
        """The network this LAA wraps (an :class:`~laa_rl.estimators.laa_net.LAANet`); a
        subclass may return another implementation of the same function and parameters
        (the ensemble's batched cell, :mod:`laa_rl.ensemble.stacked`)."""
        return LAANet(measurement_dim, target_dim, **settings)

    def clone(self, **overrides: Any) -> LAA:
        """A new LAA with the same weights and scales; ``overrides`` replace constructor
        arguments (e.g. ``out_key``, ``age_key``, ``carry_lstm_state``; not the sizes)."""
        kwargs = {**self.init_kwargs, **overrides}
        new = type(self)(**kwargs)
        new.load_state_dict(self.state_dict())
        return new

    # --- the network's sizes, settings, layers and scales, read through the LAA --------
    use_age = _of_net("use_age", "``Delta(t)`` is an input of the network.")
    hidden_size = _of_net("hidden_size", "LSTM and FC1 width.")
    input_size = _of_net("input_size", "``|I(t)|``: target_dim + measurement_dim (+ 2).")
    parameterisation = _of_net("parameterisation", "``'relative'`` or ``'raw'``.")
    age_transform = _of_net("age_transform", "How the age enters ``phi``.")
    age_scale = _of_net("age_scale", "The divisor of ``age_transform='scale'`` (slots).")
    increment_scale = _of_net("increment_scale", "``'constant'`` or ``'age'``.")
    angle_components = _of_net("angle_components", "Measurement indices that are angles.")
    invariant_components = _of_net("invariant_components", "Indices not fed absolutely.")
    lstm = _of_net("lstm", "The ``nn.LSTMCell``.")
    fc1 = _of_net("fc1", "FC1 (``nn.Linear``, ReLU after it).")
    fc2 = _of_net("fc2", "FC2 (``nn.Linear``, linear).")
    feature_scale = _of_net("feature_scale", "Buffer [measurement_dim]: ``y~``'s ranges.")
    delta_scale = _of_net("delta_scale", "Buffer [target_dim]: the increment scale.")
    hold_error = _of_net("hold_error", "Buffer [AGE_GRID_SIZE, target_dim]: sigma_c.")
    scale_given = _of_net("scale_given", "Buffer bool [2]: feature / delta scale set.")
    features = _of_net("features", "The network's ``phi`` (:meth:`LAANet.features`).")
    decode = _of_net("decode", "The network's ``psi`` (:meth:`LAANet.decode`).")
    hold_error_at = _of_net("hold_error_at", "``sigma(Delta)`` (:meth:`LAANet.hold_error_at`).")
    output_scale = _of_net("output_scale", "One unit of FC2's output, in units of ``y``.")

    @property
    def scaling_fitted(self) -> bool:
        """True once both scales are set (given or fitted)."""
        return self.net.scaling_fitted

    @property
    def compute_dtype(self) -> torch.dtype:
        """The weights' dtype: the inputs are cast to it and the estimate written in it."""
        return self.net.dtype

    # --- state keys --------------------------------------------------------------------
    @property
    def prev_key(self) -> NestedKey:
        """Key of ``y^(t-1)`` (``f"{out_key}_prev"``)."""
        return self.key("prev")

    @property
    def h_key(self) -> NestedKey:
        """Key of the LSTM ``h`` [*B, 1, hidden] (``f"{out_key}_h"``)."""
        return self.key("h")

    @property
    def c_key(self) -> NestedKey:
        """Key of the LSTM ``c`` [*B, 1, hidden] (``f"{out_key}_c"``)."""
        return self.key("c")

    @property
    def state_keys(self) -> list[NestedKey]:
        """Recurrent keys in the tensordict: previous estimate, LSTM h, LSTM c."""
        return [self.prev_key, self.h_key, self.c_key]

    # --- one slot ----------------------------------------------------------------------
    def step(
        self,
        prev: torch.Tensor,
        y_tilde: torch.Tensor,
        age: torch.Tensor | None,
        h: torch.Tensor,
        c: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One slot, differentiable: returns ``(y^(t), h(t), c(t))``; ``h, c`` are [*B, hidden]
        (the network's :meth:`~laa_rl.estimators.laa_net.LAANet.forward`)."""
        return self.net(prev, y_tilde, age, h, c)

    def restart(
        self, y_tilde: torch.Tensor, is_init: torch.Tensor, state: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(y^(t-1), h, c)`` the cell uses from the stored ``state`` (``prev`` [*B, D],
        ``h``, ``c`` [*B, 1, hidden]): where ``is_init`` [*B] is set, ``y~(t)``'s state part
        and zeros; ``(h, c)`` zero everywhere without ``carry_lstm_state``."""
        anchor = y_tilde[..., : self.target_dim]
        init = is_init.unsqueeze(-1)
        prev = torch.where(init, anchor, state["prev"])
        h, c = state["h"][..., 0, :], state["c"][..., 0, :]
        if not self.carry_lstm_state:
            return prev, torch.zeros_like(h), torch.zeros_like(c)
        keep = init.logical_not()
        return prev, h * keep, c * keep

    def _step(self, inputs: StepInputs, state: State) -> tuple[torch.Tensor, State, State]:
        prev, h, c = self.restart(inputs.measurement, inputs.is_init, state)
        estimate, h, c = self.step(prev, inputs.measurement, inputs.age, h, c)
        return estimate, {"prev": estimate, "h": h.unsqueeze(-2), "c": c.unsqueeze(-2)}, {}

    def effective_state(
        self, td: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(y^(t-1), h, c)`` the cell really uses at each slot of ``td`` (resets applied).

        ``h, c`` are ``[*B, hidden]``. Works on any batch shape, e.g. a ``[N, T]`` rollout.
        """
        inputs = self.read_inputs(td)
        prev, h, c = self.restart(inputs.measurement, inputs.is_init, self.read_state(td, inputs))
        lead = td.batch_size
        return prev.reshape(*lead, -1), h.reshape(*lead, -1), c.reshape(*lead, -1)

    def age_input(self, td: TensorDictBase) -> torch.Tensor | None:
        """The age entries the net reads (``None`` without age), [*B, 2] in the weights'
        dtype, checked as the base checks every input."""
        if not self.use_age:
            return None
        age = require_input(td, self.age_key, type(self).__name__)
        check_age(age, self.age_key)
        dtype = self.compute_dtype
        return age if age.dtype == dtype else age.to(dtype)

    # --- a whole sequence ------------------------------------------------------------------
    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        """The same cell as a call, stepped over the time dim on plain tensors (no
        tensordict per slot), the restarts applied only at the slots that have one. The
        estimate feeds back into the next slot's input, so the loop is sequential in time;
        it is the recurrence of a call, so the estimates equal a slot-by-slot rollout."""
        y_seq, age, is_init = inputs.measurement, inputs.age, inputs.is_init
        n, n_t = is_init.shape
        restarts = is_init.any(0).tolist()
        out = y_seq.new_empty(n, n_t, self.target_dim)
        zeros = y_seq.new_zeros(n, self.hidden_size)
        prev, h, c = y_seq[:, 0, : self.target_dim], zeros, zeros
        for t in range(n_t):
            y_t = y_seq[:, t]
            if restarts[t]:
                init = is_init[:, t, None]
                prev = torch.where(init, y_t[:, : self.target_dim], prev)
                h, c = h.masked_fill(init, 0.0), c.masked_fill(init, 0.0)
            if not self.carry_lstm_state:
                h, c = zeros, zeros
            prev, h, c = self.step(prev, y_t, None if age is None else age[:, t], h, c)
            out[:, t] = prev
        return out

    # --- scaling ---------------------------------------------------------------------------
    @torch.no_grad()
    def fit_scaling(
        self,
        data: TensorDictBase,
        *,
        min_scale: float = 1e-3,
        truth_key: NestedKey = keys.MEASUREMENT,
        true_age_key: NestedKey = keys.AGE,
    ) -> None:
        """Fit the scales not given at construction from a rollout (no-op for ``raw``).

        ``data`` holds, over any batch shape, the LAA's ``measurement_key`` (y~), the true
        measurement y at ``truth_key``, and the true age at ``true_age_key`` for the
        hold-error curve (binned by the true state-group age whatever age the LAA reads;
        the curve is kept as it is when that key is absent). ``delta_scale`` becomes the std
        of ``y - y~`` over the target components, ``feature_scale`` the RMS of the wrapped
        ``y~``; all floored at ``min_scale``
        (:meth:`~laa_rl.estimators.laa_net.LAANet.fit_scaling`).
        """
        owner = type(self).__name__
        size = self.measurement_dim
        y_tilde = require_input(data, self.measurement_key, owner).reshape(-1, size).float()
        truth = require_input(data, truth_key, owner).reshape(-1, size).float()
        age = data.get(true_age_key, None)
        if age is not None:
            age = age.reshape(-1, NUM_AGE_GROUPS)[:, 0].float()
        self.net.fit_scaling(y_tilde, truth, age, min_scale=min_scale)

    def extra_repr(self) -> str:
        return (
            f"age_key={self.age_key!r}, out_key={self.out_key!r}, "
            f"carry_lstm_state={self.carry_lstm_state}"
        )
