"""K LAAs as one batched model: parameters stacked over a leading model dim, one update.

``nn.LSTMCell``'s kernel takes one weight matrix, so the stacked models run
:class:`PythonCellLAA`, an :class:`~laa_rl.estimators.laa.LAA` whose network
(:class:`PythonCellNet`) has its cell written out in tensor ops (the same gates, in
``nn.LSTMCell``'s order ``i, f, g, o``, on the same parameters), each linear layer a
batched matrix product (``baddbmm``) when its weight is stacked ``[K, out, in]``. The K
models then run as one call of the LAA's own code (its input scaling, output map and the
fitted hold-error curve, broadcast over the model dim) through
``torch.func.functional_call`` with the stacked parameters and buffers
(:meth:`StackedLAA.batched`): one update's kernel launches for K models. The stacked
losses are :mod:`laa_rl.ensemble.stacked_loss`. :meth:`StackedLAA.vmapped` runs any
function of one LAA under ``torch.func.vmap`` instead (model k's tensors in each call).

The parameters are the LAA's own ``state_dict`` entries stacked: :meth:`StackedLAA.export`
gives model k's ``state_dict``, exactly what a run of that model alone holds, and
:meth:`StackedLAA.load_member` puts one back, so checkpoints are interchangeable.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

from laa_rl.estimators.base import next_key
from laa_rl.estimators.laa import LAA
from laa_rl.estimators.laa_net import LAANet


class PythonCellNet(LAANet):
    """An :class:`~laa_rl.estimators.laa_net.LAANet` whose LSTM cell is plain tensor ops, so
    that it runs on K stacked models at once (weights ``[K, out, in]``: :func:`linear`) or
    under ``torch.func.vmap``.

    Same parameters, same ``state_dict`` and the same function as :class:`LAANet` (up to
    float rounding: the fused kernel sums the gates in another order). With
    ``zero_state=True`` (an LAA with ``carry_lstm_state=False``) the incoming ``(h, c)`` are
    zero by construction (the LAA zeroes them every slot, the zero-state replay starts from
    zeros), so the recurrent product and the forget gate's rows are skipped: their
    gradients, exactly 0 in a lone LAA, come out 0 (the forget rows) or absent
    (``weight_hh``, which the trainer fills with zeros so that Adam's weight decay reaches
    it as in a lone run).
    """

    def __init__(self, *args: Any, zero_state: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.zero_state = bool(zero_state)
        hidden = self.hidden_size  # the rows of the input, cell and output gates
        keep = torch.cat([torch.arange(hidden), torch.arange(2 * hidden, 4 * hidden)])
        self.register_buffer("gate_rows", keep, persistent=False)

    def forward(
        self,
        prev: torch.Tensor,
        y_tilde: torch.Tensor,
        age: torch.Tensor | None,
        h: torch.Tensor,
        c: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One slot, differentiable: ``(y^(t), h(t), c(t))``, any leading batch shape; with
        stacked weights (``[K, out, in]``), the inputs are ``[K, *B, ...]``, row k model k's."""
        x = self.features(prev, y_tilde, age)
        cell = self.lstm
        if not self.zero_state:
            gates = linear(x, cell.weight_ih, cell.bias_ih)
            gates = gates + linear(h, cell.weight_hh, cell.bias_hh)
            in_gate, forget_gate, cell_gate, out_gate = gates.chunk(4, dim=-1)
            c = torch.sigmoid(forget_gate) * c + torch.sigmoid(in_gate) * _tanh(cell_gate)
        else:  # (h, c) are zero: h W_hh^T is 0 and the forget gate multiplies 0, so only the
            # rows of the input, cell and output gates are computed
            keep = self.gate_rows
            bias = cell.bias_ih.index_select(-1, keep) + cell.bias_hh.index_select(-1, keep)
            gates = linear(x, cell.weight_ih.index_select(-2, keep), bias)
            in_gate, cell_gate, out_gate = gates.chunk(3, dim=-1)
            c = torch.sigmoid(in_gate) * _tanh(cell_gate)
        h = torch.sigmoid(out_gate) * _tanh(c)
        hidden = torch.relu(linear(h, self.fc1.weight, self.fc1.bias))
        out = linear(hidden, self.fc2.weight, self.fc2.bias)
        return self.decode(out, y_tilde, age), h, c


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``F.linear`` of one layer (``weight`` [out, in]), or of K stacked layers (``weight``
    [K, out, in], ``bias`` [K, out], ``x`` [K, *B, in]) as one ``baddbmm``."""
    if weight.dim() == 2:
        return F.linear(x, weight, bias)
    k, size = x.shape[0], x.shape[-1]
    out = torch.baddbmm(bias.unsqueeze(-2), x.reshape(k, -1, size), weight.transpose(-1, -2))
    return out.reshape(*x.shape[:-1], weight.shape[-2])


class PythonCellLAA(LAA):
    """An :class:`~laa_rl.estimators.laa.LAA` around a :class:`PythonCellNet` (the same
    constructor, keys and ``state_dict``), what :class:`StackedLAA` runs."""

    def build_net(self, measurement_dim: int, target_dim: int, **settings: Any) -> LAANet:
        """A :class:`PythonCellNet`, told whether the LSTM state is always zero."""
        zero_state = not self.carry_lstm_state
        return PythonCellNet(measurement_dim, target_dim, zero_state=zero_state, **settings)


def _tanh(x: torch.Tensor) -> torch.Tensor:
    """``tanh(x)`` as ``2 sigmoid(2 x) - 1``: the same function (to float rounding), and
    torch's CPU ``sigmoid`` kernel is several times faster than its ``tanh``."""
    return torch.sigmoid(2.0 * x) * 2.0 - 1.0


class _Call(nn.Module):
    """``forward`` calls ``fn(laa, *args)``: what ``functional_call`` reparametrises."""

    def __init__(self, laa: LAA, fn: Callable) -> None:
        super().__init__()
        self.laa = laa
        self.fn = fn

    def forward(self, *args):
        return self.fn(self.laa, *args)


def _step(laa: LAA, prev, y_tilde, age, h, c):
    return laa.step(prev, y_tilde, age, h, c)


class StackedLAA(nn.Module):
    """K LAAs of one architecture with their parameters and buffers stacked on dim 0.

    Args:
        members: the K LAAs (same sizes and input form; their scales may differ). Their
            weights and buffers are copied; ``template`` (a :class:`PythonCellLAA` of the
            same settings) is what ``functional_call`` runs with model k's tensors.
    """

    def __init__(self, members: Sequence[LAA]) -> None:
        super().__init__()
        if not members:
            raise ValueError("StackedLAA needs at least one member")
        self.num_models = len(members)
        self.template = PythonCellLAA(**members[0].init_kwargs)
        self.template.load_state_dict(members[0].state_dict())
        params, buffers = stack_module_state(list(members))
        self.param_names = list(params)
        self.stacked = nn.ParameterDict(
            {_safe(k): nn.Parameter(v.detach().clone()) for k, v in params.items()}
        )
        self.buffer_names = [k for k, _ in members[0].named_buffers(remove_duplicate=False)]
        self.buffer_names = [k for k in self.buffer_names if k in members[0].state_dict()]
        for name in self.buffer_names:
            self.register_buffer(_safe(name), buffers[name].clone())

    # --- the members' state ----------------------------------------------------------------
    def member_state(self) -> tuple[dict, dict]:
        """``(params, buffers)`` by LAA name, each ``[K, ...]`` (the stacked tensors)."""
        params = {k: self.stacked[_safe(k)] for k in self.param_names}
        buffers = {k: getattr(self, _safe(k)) for k in self.buffer_names}
        return params, buffers

    def parameters_in_order(self) -> list[nn.Parameter]:
        """The stacked parameters in the order of ``LAA.parameters()`` (the optimizer's)."""
        return [self.stacked[_safe(k)] for k in self.param_names]

    def export(self, k: int) -> dict[str, torch.Tensor]:
        """Model ``k``'s ``state_dict``: the keys and shapes of a lone LAA's."""
        params, buffers = self.member_state()
        out = {name: params[name][k].detach().clone() for name in self.param_names}
        out.update({name: buffers[name][k].clone() for name in self.buffer_names})
        return {name: out[name] for name in self.template.state_dict()}

    @torch.no_grad()
    def load_member(self, k: int, state_dict: Mapping[str, torch.Tensor]) -> None:
        """Put a lone LAA's ``state_dict`` into slot ``k``."""
        params, buffers = self.member_state()
        for name, tensor in {**params, **buffers}.items():
            tensor[k].copy_(state_dict[name])

    def to_laa(self, k: int, laa: LAA) -> LAA:
        """Load model ``k`` into ``laa`` (an LAA of the same architecture); returns it."""
        laa.load_state_dict(self.export(k))
        return laa

    # --- batched calls ---------------------------------------------------------------------
    def _prefixed(self) -> tuple[dict, dict]:
        params, buffers = self.member_state()
        return {f"laa.{k}": v for k, v in params.items()}, {
            f"laa.{k}": v for k, v in buffers.items()
        }

    def batched(self, fn: Callable, *args):
        """``fn(laa, *args)`` once, ``laa`` holding the K models' stacked tensors: weights
        ``[K, out, in]``, vector buffers ``[K, 1, n]`` (they broadcast over a ``[K, B, ...]``
        batch), the hold-error curves ``[K, grid, C]``; ``args`` are ``[K, B, ...]``."""
        params, buffers = self._prefixed()
        buffers = {k: v.unsqueeze(1) if v.dim() == 2 else v for k, v in buffers.items()}
        return functional_call(_Call(self.template, fn), (params, buffers), args)

    def vmapped(self, fn: Callable, *args):
        """``fn(laa_k, *args_k)`` for every model k at once; ``args`` are ``[K, ...]``."""
        module = _Call(self.template, fn)
        params, buffers = self._prefixed()

        def one(p, b, *a):
            return functional_call(module, (p, b), a)

        return vmap(one)(params, buffers, *args)

    def step(self, prev, y_tilde, age, h, c):
        """``LAA.step`` of every model on its own inputs ``[K, B, ...]`` (:meth:`batched`)."""
        return self.batched(_step, prev, y_tilde, age, h, c)

    def losses(self, loss_fn: Callable, batch: TensorDictBase) -> torch.Tensor:
        """``[K]`` losses, model k on ``batch[k]`` (a ``[K, B]`` tensordict)."""
        fields = batch.to_dict()
        size = batch.batch_size[1:]

        def one(laa, data):
            return loss_fn(laa, TensorDict(data, batch_size=size))

        return self.vmapped(one, fields)


def _safe(name: str) -> str:
    """A parameter name usable as a module attribute (no dots)."""
    return name.replace(".", "__")


class StackedOnlineLAA(TensorDictModuleBase):
    """The K models online over one env batch of ``K * N`` envs, env ``k * N + n`` read by
    model k: the tensordict module :class:`LAA` is, batched over the models.

    Reads and writes the keys of the template LAA (its ``out_key`` and recurrent state).
    """

    def __init__(self, stacked: StackedLAA, envs_per_model: int) -> None:
        super().__init__()
        self.stacked = stacked
        self.envs_per_model = int(envs_per_model)
        laa = stacked.template
        self.in_keys = list(laa.in_keys)
        self.out_keys = list(laa.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        laa = self.stacked.template
        k, n = self.stacked.num_models, self.envs_per_model
        inputs = laa.read_inputs(tensordict)  # the LAA's reading, checks and restart
        state = laa.read_state(tensordict, inputs)
        prev, h, c = laa.restart(inputs.measurement, inputs.is_init, state)

        def per_model(x):
            return None if x is None else x.reshape(k, n, *x.shape[1:])

        estimate, h, c = self.stacked.step(
            per_model(prev),
            per_model(inputs.measurement),
            per_model(inputs.age),
            per_model(h),
            per_model(c),
        )
        estimate = estimate.reshape(k * n, -1)
        tensordict.set(laa.out_key, estimate)
        tensordict.set(next_key(laa.prev_key), estimate)
        tensordict.set(next_key(laa.h_key), h.reshape(k * n, 1, -1))
        tensordict.set(next_key(laa.c_key), c.reshape(k * n, 1, -1))
        return tensordict
