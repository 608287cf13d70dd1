"""The LAA's one-slot cell with its input scaling folded into one gate matrix: the online
estimator's fast path (``docs/online.md``, "Cost").

:meth:`laa_rl.estimators.laa.LAA.step` builds ``phi(I(t))`` (an increment, a scaled and
masked measurement, a scaled age), runs ``nn.LSTMCell`` and FC1 / FC2, and decodes: some
twenty small torch ops a slot, whose fixed cost dominates at one stream. :class:`FusedLAACell`
computes the same function from the same weights with fewer, larger ops:

* the scalings are folded into the gate weights: the gates are one product of
  ``u = [y^(t-1) - s~(t), y~(t) (the components the net reads), wrap(angles), age, h]``
  with one matrix (the increment is formed first, as the LAA does, so positions of
  +-1000 m never enter the product);
* with ``carry_lstm_state=False`` (``h = c = 0`` every slot) the forget gate and the
  recurrent weights are dropped (they multiply zeros);
* the output scale ``delta_scale`` is folded into FC2;
* few streams run in numpy (no torch dispatch), many in torch on views of the same arrays
  (its GEMM, and ``tanh(x) = 2 sigmoid(2x) - 1``: torch's CPU sigmoid kernel is faster than
  its tanh).

It is a reassociation of the LAA's float arithmetic, not the same ops: it equals the
eager step to float rounding (checked at construction on a probe batch,
:meth:`FusedLAACell.check`; the online tests compare it with ``filter_sequence`` to 1e-6).
:func:`fusable` says which LAAs it covers (every setting of the LAA as of this module:
``relative`` / ``raw``, every age transform, constant and age increment scales).
"""

from __future__ import annotations

import math

import numpy as np
import torch

#: streams stepped at once from which the torch backend is used (numpy below)
TORCH_FROM = 48


def fusable(laa: torch.nn.Module) -> str | None:
    """``None`` if :class:`FusedLAACell` covers ``laa``, else the reason it does not."""
    needed = ("lstm", "fc1", "fc2", "parameterisation", "age_transform", "increment_scale")
    missing = [name for name in needed if not hasattr(laa, name)]
    if missing:
        return f"it has no {missing}"
    if not isinstance(laa.lstm, torch.nn.LSTMCell) or laa.lstm.bias_ih is None:
        return "its cell is not an nn.LSTMCell with biases"
    if laa.parameterisation not in ("relative", "raw"):
        return f"parameterisation={laa.parameterisation!r}"
    if laa.age_transform not in ("scale", "log1p", "none"):
        return f"age_transform={laa.age_transform!r}"
    if laa.increment_scale not in ("constant", "age"):
        return f"increment_scale={laa.increment_scale!r}"
    return None


class FusedLAACell:
    """An LAA's step on numpy arrays, with its recurrent state ``(prev, h, c)`` per stream.

    Args:
        laa: a :class:`~laa_rl.estimators.laa.LAA` (its weights are copied: later changes
            to the module are not seen).
        num_streams: streams (rows of the state).

    The interface is the online cores' (:mod:`laa_rl.online.cores`): :meth:`step` steps
    some rows by one slot; ``state`` holds ``prev``, ``h``, ``c`` as tensors sharing memory
    with the arrays the cell updates.
    """

    def __init__(self, laa: torch.nn.Module, *, num_streams: int) -> None:
        reason = fusable(laa)
        if reason is not None:
            raise ValueError(f"the LAA cannot be fused: {reason}")
        self.laa = laa
        dtype = laa.fc1.weight.dtype
        self.dtype = dtype
        self.np_dtype = np.dtype(str(dtype).removeprefix("torch."))
        d, m, hidden = int(laa.target_dim), int(laa.measurement_dim), int(laa.hidden_size)
        self.d, self.m, self.hidden = d, m, hidden
        self.carry = bool(laa.carry_lstm_state)
        self.use_age = bool(laa.use_age)
        self.relative = laa.parameterisation == "relative"
        # the raw form reads the age as it is (LAA.features)
        self.age_transform = laa.age_transform if self.relative else "none"
        self.age_increment = laa.increment_scale == "age"
        self._fold(laa)
        s = num_streams
        self.prev = np.zeros((s, d), dtype=self.np_dtype)
        self.h = np.zeros((s, hidden), dtype=self.np_dtype)
        self.c = np.zeros((s, hidden), dtype=self.np_dtype)
        self.state = {name: torch.from_numpy(getattr(self, name)) for name in ("prev", "h", "c")}
        self._buffers: dict[int, dict[str, np.ndarray]] = {}

    # --- the folded weights ------------------------------------------------------------
    def _fold(self, laa: torch.nn.Module) -> None:
        """The gate matrix ``W [len(u), gates]`` and bias of ``u`` (module doc), FC1, FC2."""
        with torch.no_grad():
            w_ih = laa.lstm.weight_ih.double().T  # [input, 4H], columns i, f, g, o
            w_hh = laa.lstm.weight_hh.double().T
            bias = (laa.lstm.bias_ih + laa.lstm.bias_hh).double()
            d, m, hidden = self.d, self.m, self.hidden
            rows, parts = [], {}  # rows of u: their weight rows, and u's layout
            w_prev, w_y = w_ih[:d], w_ih[d : d + m]
            w_age = w_ih[d + m :] if self.use_age else None
            if self.relative:
                fs = laa.feature_scale.double()
                mask = laa.net.absolute_mask.double() if laa.invariant_components else torch.ones(m)
                angles = [int(i) for i in laa.angle_components]
                read = [j for j in range(m) if mask[j] != 0]  # components the net reads
                linear = [j for j in read if j not in angles]
                wrapped = [j for j in read if j in angles]
                rows.append(w_prev / laa.delta_scale.double()[:, None])  # prev - s~
                rows.append(w_y[linear] / fs[linear, None])
                rows.append(w_y[wrapped] / fs[wrapped, None])
                parts.update(linear=linear, wrapped=wrapped)
            else:  # raw: u = [prev, y~, age]
                rows += [w_prev, w_y]
                parts.update(linear=list(range(m)), wrapped=[])
            if w_age is not None:
                scale = laa.age_scale if self.age_transform == "scale" else 1.0
                rows.append(w_age / scale)
            if self.carry:
                rows.append(w_hh)
            w = torch.cat(rows, 0)
            i, f, g, o = (slice(k * hidden, (k + 1) * hidden) for k in range(4))
            # columns [i, (f,) o, g]: the sigmoid gates, then the tanh gate
            order = [i, f, o, g] if self.carry else [i, o, g]
            w = torch.cat([w[:, s] for s in order], 1)
            bias = torch.cat([bias[s] for s in order])
            self.n_sigmoid = (len(order) - 1) * hidden
            fc2_w, fc2_b = laa.fc2.weight.double().T, laa.fc2.bias.double()
            self.out_scale = None
            if self.relative and not self.age_increment:  # delta_scale into FC2
                delta = laa.delta_scale.double()
                fc2_w, fc2_b = fc2_w * delta, fc2_b * delta
            arrays = {
                "w": w,
                "bias": bias,
                "w1": laa.fc1.weight.double().T,
                "b1": laa.fc1.bias.double(),
                "w2": fc2_w,
                "b2": fc2_b,
            }
            # torch: the tanh gate's columns doubled (tanh(x) = 2 sigmoid(2x) - 1)
            w_t, b_t = w.clone(), bias.clone()
            w_t[:, self.n_sigmoid :] *= 2
            b_t[self.n_sigmoid :] *= 2
            arrays.update(w_t=w_t, bias_t=b_t)
        for name, value in arrays.items():
            setattr(self, name, value.detach().to(self.dtype).numpy().copy())
        self.linear = np.asarray(parts["linear"], dtype=np.int64)
        self.wrapped = np.asarray(parts["wrapped"], dtype=np.int64)
        # u's layout: [prev-part d | linear | wrapped | age 2 | h H]
        self.n_linear, self.n_wrapped = self.linear.size, self.wrapped.size
        self.u_size = self.w.shape[0]
        self.age_at = d + self.n_linear + self.n_wrapped
        self.h_at = self.age_at + (2 if self.use_age else 0)
        self.linear_slice = _as_slice(self.linear)
        names = ("w_t", "bias_t", "w1", "b1", "w2", "b2")
        self._torch_weights = {n: torch.from_numpy(getattr(self, n)) for n in names}

    # --- one slot ----------------------------------------------------------------------
    def _buffer(self, k: int) -> dict[str, np.ndarray]:
        """Work arrays for ``k`` rows (kept for the sizes seen: one per batch size)."""
        buf = self._buffers.get(k)
        if buf is None:
            if len(self._buffers) > 8:
                self._buffers.clear()
            dt = self.np_dtype
            buf = {
                "u": np.zeros((k, self.u_size), dtype=dt),
                "gates": np.empty((k, self.w.shape[1]), dtype=dt),
                "hid": np.empty((k, self.hidden), dtype=dt),
                "out": np.empty((k, self.d), dtype=dt),
                "h": np.empty((k, self.hidden), dtype=dt),
                "c": np.empty((k, self.hidden), dtype=dt),
            }
            self._buffers[k] = buf
        return buf

    def step(
        self,
        rows: np.ndarray | None,
        y_tilde: np.ndarray,
        age: np.ndarray,
        received: np.ndarray,
        is_init: np.ndarray,
        any_init: bool = True,
    ) -> np.ndarray:
        """One slot of ``rows`` (int64 [K]; ``None``: every stream): ``y_tilde`` [K, m],
        ``age`` [K, 2] (slots), ``is_init`` bool [K]; returns the estimate float64 [K, d]
        and updates the rows' state (``received`` is not read: the LAA sees it through
        the age)."""
        k = y_tilde.shape[0]
        buf = self._buffer(k)
        u = buf["u"]
        y = y_tilde.astype(self.np_dtype, copy=False)
        anchor = y[:, : self.d]
        prev = self.prev if rows is None else self.prev[rows]
        if any_init:  # restart as the LAA does: y^(-1) = y~(0), h = c = 0
            prev = np.where(is_init[:, None], anchor, prev)
        d = self.d
        if self.relative:
            np.subtract(prev, anchor, out=u[:, :d])
        else:
            u[:, :d] = prev
        if self.linear_slice is not None:
            u[:, d : d + self.n_linear] = y[:, self.linear_slice]
        else:
            u[:, d : d + self.n_linear] = y[:, self.linear]
        if self.n_wrapped:  # wrap to [-pi, pi), as laa_scaling.wrap_angle
            span = u[:, d + self.n_linear : self.age_at]
            np.add(y[:, self.wrapped], self.np_dtype.type(math.pi), out=span)
            np.remainder(span, self.np_dtype.type(2 * math.pi), out=span)
            np.subtract(span, self.np_dtype.type(math.pi), out=span)
        age_f = None
        if self.use_age or self.age_increment:
            age_f = age.astype(self.np_dtype)
        if self.use_age:
            a = u[:, self.age_at : self.h_at]
            if self.age_transform == "log1p":
                np.multiply(np.sign(age_f), np.log1p(np.abs(age_f)), out=a)
            else:  # scale (folded into the weights) or none
                a[...] = age_f
        if self.carry:
            h_in = self.h if rows is None else self.h[rows]
            c_in = self.c if rows is None else self.c[rows]
            if any_init:
                h_in = np.where(is_init[:, None], 0, h_in)
                c_in = np.where(is_init[:, None], 0, c_in)
            u[:, self.h_at :] = h_in
        else:
            c_in = None
        if rows is None:  # every stream: h and c are computed into the state itself
            h_out, c_out = self.h, self.c
            if c_in is not None:
                c_in = c_in.copy()  # (it is the state c: read after c is written)
        else:
            h_out, c_out = buf["h"], buf["c"]
        if k >= TORCH_FROM:
            h, c, out = self._cell_torch(buf, c_in, h_out, c_out)
        else:
            h, c, out = self._cell_numpy(buf, c_in, h_out, c_out)
        if self.age_increment:  # the hold error at the age: the LAA's own curve
            with torch.no_grad():
                scale = self.laa.hold_error_at(torch.from_numpy(age_f)).numpy()
            estimate = anchor + scale * out
        elif self.relative:
            estimate = anchor + out
        else:
            estimate = out.copy()
        if rows is None:  # (h and c are already there)
            self.prev[...] = estimate
        else:
            self.prev[rows] = estimate
            self.h[rows] = h
            self.c[rows] = c
        return estimate.astype(np.float64)

    def _cell_numpy(self, buf: dict, c_in: np.ndarray | None, h: np.ndarray, c: np.ndarray):
        gates, hid, out = buf["gates"], buf["hid"], buf["out"]
        hidden, ns = self.hidden, self.n_sigmoid
        np.matmul(buf["u"], self.w, out=gates)
        np.add(gates, self.bias, out=gates)
        sig = gates[:, :ns]
        np.negative(sig, out=sig)
        np.exp(sig, out=sig)
        np.add(sig, 1, out=sig)
        np.reciprocal(sig, out=sig)
        g = gates[:, ns:]
        np.tanh(g, out=g)
        i = gates[:, :hidden]
        o = gates[:, ns - hidden : ns]
        np.multiply(i, g, out=c)
        if c_in is not None:
            c += gates[:, hidden : 2 * hidden] * c_in
        np.tanh(c, out=h)
        np.multiply(h, o, out=h)
        np.matmul(h, self.w1, out=hid)
        np.add(hid, self.b1, out=hid)
        np.maximum(hid, 0, out=hid)
        np.matmul(hid, self.w2, out=out)
        np.add(out, self.b2, out=out)
        return h, c, out

    def _cell_torch(self, buf: dict, c_in: np.ndarray | None, h_np: np.ndarray, c_np: np.ndarray):
        t = buf.get("torch")
        if t is None:  # torch views of the numpy work arrays, and of the weights
            t = {key: torch.from_numpy(value) for key, value in buf.items()}
            t["tmp"] = torch.empty_like(t["c"])
            buf["torch"] = t
        tw = self._torch_weights
        hidden, ns = self.hidden, self.n_sigmoid
        gates, tmp = t["gates"], t["tmp"]
        state = h_np is self.h
        h = self.state["h"] if state else t["h"]
        c = self.state["c"] if state else t["c"]
        torch.addmm(tw["bias_t"], t["u"], tw["w_t"], out=gates)
        gates.sigmoid_()  # every gate; the tanh gate's columns were doubled
        g = gates[:, ns:].mul_(2).sub_(1)  # tanh(g) = 2 sigmoid(2g) - 1
        torch.mul(gates[:, :hidden], g, out=c)
        if c_in is not None:
            c.addcmul_(gates[:, hidden : 2 * hidden], torch.from_numpy(c_in))
        torch.mul(c, 2, out=tmp).sigmoid_().mul_(2).sub_(1)  # tanh(c) = 2 sigmoid(2c) - 1
        torch.mul(gates[:, ns - hidden : ns], tmp, out=h)  # h = o tanh(c)
        torch.addmm(tw["b1"], h, tw["w1"], out=t["hid"]).relu_()
        out = buf["out"]  # FC2's few outputs: numpy's product is cheaper at that shape
        np.matmul(buf["hid"], self.w2, out=out)
        np.add(out, self.b2, out=out)
        return h_np, c_np, out

    # --- the self-check ----------------------------------------------------------------
    def check(self, atol: float = 1e-4) -> float:
        """The largest difference between this cell and ``laa.step`` on a probe batch (both
        backends, from zero state and from a carried one), relative to the increments'
        scale; ``ValueError`` when above ``atol`` (the LAA changed in a way this cell does
        not know)."""
        laa, d, m = self.laa, self.d, self.m
        gen = torch.Generator().manual_seed(0)
        worst = 0.0
        for k in (3, TORCH_FROM):
            probe = FusedLAACell(laa, num_streams=k)
            y = torch.randn(k, m, generator=gen, dtype=torch.float64) * 2
            prev = y[:, :d] + torch.randn(k, d, generator=gen, dtype=torch.float64) * 0.5
            age = torch.randint(0, 40, (k, 1), generator=gen).double().expand(k, 2)
            h0 = torch.randn(k, self.hidden, generator=gen) * 0.5
            c0 = torch.randn(k, self.hidden, generator=gen) * 0.5
            probe.prev[...] = prev.numpy()
            if self.carry:
                probe.h[...], probe.c[...] = h0.numpy(), c0.numpy()
            else:
                h0, c0 = torch.zeros_like(h0), torch.zeros_like(c0)
            no = np.zeros(k, dtype=bool)
            got = probe.step(None, y.numpy(), age.contiguous().numpy(), no, no, False)
            with torch.no_grad():
                want = laa.step(
                    prev.to(self.dtype),
                    y.to(self.dtype),
                    age.to(self.dtype) if self.use_age else None,
                    h0.to(self.dtype),
                    c0.to(self.dtype),
                )
            scale = (want[0].double() - y[:, :d]).abs().max().clamp_min(1.0)
            error = (torch.from_numpy(got) - want[0].double()).abs().max() / scale
            worst = max(worst, float(error))
            worst = max(worst, float((torch.from_numpy(probe.h) - want[1].double()).abs().max()))
        if not worst <= atol:
            raise ValueError(
                f"the fused LAA cell differs from LAA.step by {worst:.3g} (> {atol}): "
                "the LAA has a setting this cell does not know"
            )
        return worst


def _as_slice(index: np.ndarray) -> slice | None:
    """``index`` as a slice when it is a contiguous run (a view instead of a gather)."""
    if index.size and (np.diff(index) == 1).all():
        return slice(int(index[0]), int(index[-1]) + 1)
    if index.size == 0:
        return slice(0, 0)
    return None
