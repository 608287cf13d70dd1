"""``AgeTransform``: the estimator's last received measurement and its age of information.

Reads what :class:`~laa_rl.transforms.NetworkTransform` delivered in this slot and keeps,
per env, the freshest measurement received so far, ``y~(t)``, and its age
``Delta(t) = t - U_t`` per group (``[..., 0]`` the state part, ``measurement[...,
:target_dim]``; ``[..., 1]`` the control part, ``measurement[..., target_dim:]``; the split
is along the last dim of the measurement).

State in the tensordict
-----------------------
The transform is functional in its state, as TorchRL's ``StepCounter``: ``y~``, the stamps
``U_t`` and the noisy age's offset are read from the root tensordict (slot ``t``) and
written to ``"next"`` (slot ``t + 1``); they are also registered in the env's state spec,
so batched envs (``SerialEnv``/``ParallelEnv``) send them to their workers. Partial resets
(and a base env's native auto-reset) touch only the reset envs. The module holds only the
generator of the noisy age (it follows ``clone()``, ``.to()`` and ``state_dict()``).

The noisy age (the paper's imperfect time synchronisation) and its two models are in
:mod:`laa_rl.transforms.noisy_age`; seeding follows :mod:`laa_rl.transforms._common`.
``received_measurement`` keeps the measurement's dtype and shape ``[*B, *F]`` (any ``F``,
also a scalar ``F = ()``); ages are in its float dtype, or float32 for integer and bool
measurements (e.g. FrozenLake's state index).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform

from laa_rl import keys
from laa_rl.checks import check_choice, check_finite_positive, check_int, check_seed
from laa_rl.keys import NOISY_AGE_MODELS
from laa_rl.network.seeding import (
    clone_generator,
    seed_from_global_rng,
    seeded_generator,
    torch_seed_epoch,
)
from laa_rl.transforms._common import (
    FORWARD_ERROR,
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
from laa_rl.transforms.layout import (
    Layout,
    base_env_target_dim,
    group_specs,
    measurement_layout,
    split_index,
)
from laa_rl.transforms.noisy_age import NoiseFactors, noise_block_slots

__all__ = ["AgeTransform", "noise_block_slots"]

ORDER_HINT = (
    "AgeTransform reads what NetworkTransform writes: put NetworkTransform before "
    "AgeTransform in the Compose, and give both the same key names"
)
STATE_HINT = (
    "step the tensordict returned by env.reset() (or step_mdp of the last step), which "
    "carries the age layer's state"
)


class AgeTransform(Transform):
    """Last received measurement ``y~(t)``, its stamps and (true, noisy) age per group.

    In every slot (after the network's delivery): if a packet was delivered with a stamp
    fresher than the held one, ``y~`` becomes its payload and the stamps its stamp;
    otherwise ``y~`` is held and the age grows by one. So ``y~`` is always the freshest
    measurement received (the largest stamp): on a network that reorders packets, an older
    packet delivered late updates nothing and the age never jumps up on a delivery
    (``delivered`` True, ``fresh`` False). At reset ``y~(0) = y(0)``, stamps 0,
    ages 0 and ``received`` False (no packet).

    Args:
        in_keys: the system's measurement ``y(t)``, read at reset (and every slot in
            known-control mode): one key, or a list of one. Defaults to ``"measurement"``.
        out_keys: the key of ``y~(t)``, one key. Defaults to ``"received_measurement"``.

    Keyword Args:
        target_dim: split index along the measurement's last dim:
            ``measurement[..., :target_dim]`` is the state group, the rest the control
            group. ``None``: the ``target_dim`` class attribute of the base env (laa-rl's
            systems have one) if the env is reached through ``TransformedEnv`` layers only,
            else the whole measurement (an empty control group, whose age then follows the
            state group). Behind ``SerialEnv``/``ParallelEnv`` pass it explicitly: the
            transform never queries a batched env's workers.
        known_control: the estimator knows the control: the control part of ``y~`` is the
            current measurement's (``u(t-1)``), with stamp ``t``, age 0 and noisy age 0.
        noisy_age: also write ``noisy_age_key`` (default True).
        noisy_age_model: ``"per_packet"`` (default: one delay-estimate error per received
            packet, then growing by one a slot) or ``"per_slot"`` (a fresh draw every slot
            from the current age); see the module docstring.
        noise_scale_high: upper end of the uniform scale ``V`` (paper: 2).
        noise_std_fraction: std of the additive Gaussian as a fraction of the delay (per
            packet) or of the age (per slot) (paper: 0.1).
        seed: seed of the noisy-age generator (``None``: follows torch's global RNG, see
            :mod:`laa_rl.transforms._common`); see :meth:`set_seed`.
        delivered_measurement_key, delivered_stamp_key, slot_key: inputs, written by
            ``NetworkTransform`` (defaults from :mod:`laa_rl.keys`); a delivered stamp of
            ``-1`` means "nothing delivered".
        received_key, fresh_key, received_stamp_key, age_key, noisy_age_key,
            noisy_age_offset_key: the other outputs (defaults from :mod:`laa_rl.keys`); the offset
            ``noisy_age - age`` is written in the per-packet model only.
        reset_key: the partial-reset key; defaults to the parent env's only reset key.

    Writes: ``received`` and ``fresh`` bool ``[*B, 1]`` (a fresher packet arrived in this
    slot: the same flag under the estimators' key and the network-facing one),
    ``received_measurement`` ``[*B, *F]`` (``y~(t)``, the measurement's dtype),
    ``received_stamp`` int64 ``[*B, 2]``, ``age`` and ``noisy_age`` ``[*B, 2]`` (in slots,
    ``>= 0``, float: see the module docstring), and, per packet, ``noisy_age_offset``
    ``[*B, 2]`` (its state).

    Examples:
        >>> import torch
        >>> from torchrl.envs import Compose, GymEnv, TransformedEnv
        >>> from laa_rl.transforms import AgeTransform, NetworkTransform
        >>> env = TransformedEnv(
        ...     GymEnv("CartPole-v1"),
        ...     Compose(
        ...         NetworkTransform(0.3, 0.5, in_keys=["observation"], seed=0),
        ...         AgeTransform(in_keys=["observation"], out_keys=["received_observation"]),
        ...     ),
        ... )
        >>> td = env.reset()
        >>> td["age"], bool((td["received_observation"] == td["observation"]).all())
        (tensor([0., 0.]), True)
        >>> nxt = env.rollout(8, break_when_any_done=False)["next"]
        >>> bool((nxt["age"] == (nxt["slot"] - nxt["received_stamp"])).all())
        True
        >>> bool((nxt["noisy_age"] >= 0).all()), nxt["noisy_age"].shape
        (True, torch.Size([8, 2]))
    """

    invertible = False

    def __init__(
        self,
        in_keys: NestedKey | Sequence[NestedKey] | None = None,
        out_keys: NestedKey | Sequence[NestedKey] | None = None,
        *,
        target_dim: int | None = None,
        known_control: bool = False,
        noisy_age: bool = True,
        noisy_age_model: str = "per_packet",
        noise_scale_high: float = 2.0,
        noise_std_fraction: float = 0.1,
        seed: int | None = None,
        delivered_measurement_key: NestedKey = keys.DELIVERED_MEASUREMENT,
        delivered_stamp_key: NestedKey = keys.DELIVERED_STAMP,
        slot_key: NestedKey = keys.SLOT,
        received_key: NestedKey = keys.RECEIVED,
        received_stamp_key: NestedKey = keys.RECEIVED_STAMP,
        age_key: NestedKey = keys.AGE,
        noisy_age_key: NestedKey = keys.NOISY_AGE,
        noisy_age_offset_key: NestedKey = keys.NOISY_AGE_OFFSET,
        reset_key: NestedKey | None = None,
        fresh_key: NestedKey = keys.FRESH,
    ) -> None:
        in_key = one_key(in_keys, "AgeTransform in_keys", keys.MEASUREMENT)
        out_key = one_key(out_keys, "AgeTransform out_keys", keys.RECEIVED_MEASUREMENT)
        if target_dim is not None:
            check_int("target_dim", target_dim, 0)
        check_finite_positive("noise_scale_high", noise_scale_high, allow_zero=True)
        check_finite_positive("noise_std_fraction", noise_std_fraction, allow_zero=True)
        check_choice("noisy_age_model", noisy_age_model, NOISY_AGE_MODELS)
        check_seed(seed)
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.delivered_measurement_key = delivered_measurement_key
        self.delivered_stamp_key, self.slot_key = delivered_stamp_key, slot_key
        self.received_key, self.received_stamp_key = received_key, received_stamp_key
        self.fresh_key = fresh_key
        self.age_key = age_key
        self.noisy_age_key = noisy_age_key if noisy_age else None
        self.noisy_age_model = noisy_age_model
        per_packet = noisy_age and noisy_age_model == "per_packet"
        self.noisy_age_offset_key = noisy_age_offset_key if per_packet else None
        self._target_dim = target_dim
        self.known_control = known_control
        self.noise_scale_high, self.noise_std_fraction = noise_scale_high, noise_std_fraction
        self._seed = seed
        self._seed_epoch = -1  # torch_seed_epoch() when last seeded from the global RNG
        self._reset_key = reset_key
        self.generator: torch.Generator | None = None
        self._noise = NoiseFactors(noise_scale_high, noise_std_fraction, minus_one=per_packet)
        # set at reset: the measurement's groups and dtypes, the shape of the received flag
        # over y~
        self._layout, self._flag_shape = Layout(0, False, torch.float32, 1), ()

    @property
    def written_keys(self) -> list[NestedKey]:
        """Every key written per slot."""
        written = [self.received_key, self.fresh_key, self.out_keys[0], self.received_stamp_key]
        written.append(self.age_key)
        return written + [k for k in (self.noisy_age_key, self.noisy_age_offset_key) if k]

    # ------------------------------------------------------------------------- seeding
    def set_seed(self, seed: int | None) -> None:
        """Seed the noisy-age generator now if it exists (else when the first reset builds
        it, on the measurement's device); ``None`` goes back to following torch's global
        RNG (see :mod:`laa_rl.transforms._common`)."""
        check_seed(seed)
        self._seed = seed
        if self.generator is not None:  # the next slot draws from the new stream
            self.generator.manual_seed(seed_from_global_rng() if seed is None else seed)
            self._seed_epoch = torch_seed_epoch()
        self._noise.discard()

    def generators(self) -> dict[str, torch.Generator]:
        """The transform's random stream by name (for checkpoints: :mod:`laa_rl.rng`):
        ``"noisy_age"`` once the first reset has built it, else none."""
        return {} if self.generator is None else {"noisy_age": self.generator}

    @property
    def reset_key(self) -> NestedKey:
        return single_reset_key(self, self._reset_key)

    # ----------------------------------------------------------- state follows the module
    def clone(self) -> AgeTransform:
        """A copy with no parent and its own generator (same state) and pending draws."""
        other = super().clone()
        other.generator = clone_generator(self.generator)
        other._noise = self._noise.copy()
        return other

    def get_extra_state(self) -> dict[str, Any]:
        generator = self.generator
        return {
            "seed": self._seed,
            "generator": None if generator is None else (generator.device, generator.get_state()),
            "noise": self._noise.block,
            "noise_pos": self._noise.pos,
            # plain tuples (a NamedTuple would not load with torch.load(weights_only=True))
            "layout": (tuple(self._layout), tuple(self._flag_shape)),
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self._seed, self.generator = state["seed"], None
        if state["generator"] is not None:
            device, generator_state = state["generator"]
            self.generator = torch.Generator(device=device)
            self.generator.set_state(generator_state)
        self._noise.block, self._noise.pos = state["noise"], state["noise_pos"]
        self._seed_epoch = torch_seed_epoch()  # the loaded stream runs on from here
        layout, flag_shape = state["layout"]
        self._layout, self._flag_shape = Layout(*layout), tuple(flag_shape)

    def _apply(self, fn: Callable[[torch.Tensor], torch.Tensor], recurse: bool = True):
        # nn.Module's one hook for .to() / .cuda() / .double(), overridden as TorchRL's
        # VecNorm does: state that is no tensor (a generator) must follow the device too
        out = super()._apply(fn, recurse)
        old = self.generator
        device = None if old is None else fn(torch.empty(0, device=old.device)).device
        if device is not None and device != old.device:  # seeded from the old generator
            self.generator = seeded_generator(device, seed_from_global_rng(old))
            self._noise.discard()
        return out

    # ------------------------------------------------------------------------ target_dim
    def _configured_target_dim(self) -> int | None:
        """``target_dim`` as given, else the base env's (``None``: the whole measurement)."""
        if self._target_dim is not None:
            return self._target_dim
        return base_env_target_dim(self.parent)

    def resolve_target_dim(self, measurement_dim: int) -> int:
        """The split index for a measurement of ``measurement_dim`` entries (last dim)."""
        return split_index(self._configured_target_dim(), measurement_dim)

    def _set_layout(self, feature_shape: torch.Size, dtype: torch.dtype) -> Layout:
        """The :class:`~laa_rl.transforms.layout.Layout` of a measurement
        ``[*B, *feature_shape]`` (kept for the steps)."""
        self._layout = measurement_layout(feature_shape, dtype, self._configured_target_dim())
        return self._layout

    # ------------------------------------------------------------------------ reset/step
    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        hint = f"pass in_keys=[<the measurement key>] ({ORDER_HINT})"
        measurement = require(tensordict_reset, self.in_keys[0], "AgeTransform", hint)
        slot = require(tensordict_reset, self.slot_key, "AgeTransform", ORDER_HINT)
        batch = tensordict_reset.batch_size
        layout = self._set_layout(measurement.shape[len(batch) :], measurement.dtype)
        self._flag_shape = (*batch, *[1] * layout.feature_ndim)
        mask = reset_mask(tensordict, self.reset_key)
        self._prepare_generator(measurement.device, full_reset=mask is None)
        # read the old state first: under a native auto-reset both tensordicts are one
        held = None if mask is None else self._held_state(tensordict)
        received_measurement = measurement.clone()
        stamp = slot.expand(*slot.shape[:-1], 2).clone()
        offset = None
        if self.noisy_age_offset_key is not None:
            offset = torch.zeros(stamp.shape, dtype=layout.age_dtype, device=slot.device)
        if held is not None:  # partial reset: the other envs keep their state
            keep = ~mask.view(*batch, 1)
            received_measurement = torch.where(
                ~mask.view(self._flag_shape), held[0], received_measurement
            )
            stamp = torch.where(keep, held[1], stamp)
            offset = None if offset is None else torch.where(keep, held[2], offset)
        received = torch.zeros(slot.shape, dtype=torch.bool, device=slot.device)
        age = (slot - stamp).to(layout.age_dtype)
        noisy = None if offset is None else age + offset
        if offset is None and self.noisy_age_key is not None:  # per slot
            noisy = self._noise.slot_noisy_age(age, self.generator)
        return self._write(
            tensordict_reset, received, received_measurement, stamp, age, noisy, offset
        )

    def _held_state(self, tensordict: TensorDictBase) -> list[torch.Tensor] | None:
        """``[y~, stamps(, offset)]`` of the root tensordict, or None if any is absent."""
        state = [tensordict.get(key, None) for key in self._state_keys()]
        return None if any(v is None for v in state) else state

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        """A base env that reset some envs itself: restart their age as a reset would."""
        return native_autoreset(self, tensordict, tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.generator is not None:
            self._follow_torch_seed()
        held = read(tensordict, self.out_keys[0])
        held_stamp = read(tensordict, self.received_stamp_key)
        if held is None or held_stamp is None:  # (the error paths name the missing key)
            require(tensordict, self.out_keys[0], "AgeTransform", STATE_HINT)
            require(tensordict, self.received_stamp_key, "AgeTransform", STATE_HINT)
        delivered_stamp = read(next_tensordict, self.delivered_stamp_key)
        payload = read(next_tensordict, self.delivered_measurement_key)
        slot = read(next_tensordict, self.slot_key)
        if delivered_stamp is None or payload is None or slot is None:
            for key in (self.delivered_stamp_key, self.delivered_measurement_key, self.slot_key):
                require(next_tensordict, key, "AgeTransform", ORDER_HINT)
        layout = self._layout
        # fresher than what we hold (a delivered stamp of -1 is "nothing": never fresher)
        received = delivered_stamp > held_stamp[..., :1]
        flag = received if layout.feature_ndim == 1 else received.view(self._flag_shape)
        measurement = torch.where(flag, payload, held)
        if self.known_control:
            state_stamp = torch.where(received, delivered_stamp, held_stamp[..., :1])
            stamp = torch.cat([state_stamp, slot], -1)
            if layout.has_control_part:
                control = next_tensordict.get(self.in_keys[0])[..., layout.split :]
                measurement = torch.cat([measurement[..., : layout.split], control], -1)
        else:
            stamp = torch.where(received, delivered_stamp, held_stamp)
        # the age in its float dtype in one op (int64 difference, cast on write)
        age = torch.empty(stamp.shape, dtype=layout.age_dtype, device=stamp.device)
        torch.sub(slot, stamp, out=age)
        noisy = offset = None
        if self.noisy_age_offset_key is not None:
            held_offset = read(tensordict, self.noisy_age_offset_key)
            if held_offset is None:
                require(tensordict, self.noisy_age_offset_key, "AgeTransform", STATE_HINT)
            offset = self._noise.packet_offset(age, received, held_offset, self.generator)
            noisy = age + offset
        elif self.noisy_age_key is not None:
            noisy = self._noise.slot_noisy_age(age, self.generator)
        return self._write(next_tensordict, received, measurement, stamp, age, noisy, offset)

    def _write(
        self,
        td: TensorDictBase,
        received: torch.Tensor,
        measurement: torch.Tensor,
        stamp: torch.Tensor,
        age: torch.Tensor,
        noisy: torch.Tensor | None,
        offset: torch.Tensor | None,
    ) -> TensorDictBase:
        write(td, self.received_key, received)
        write(td, self.fresh_key, received)
        write(td, self.out_keys[0], measurement)
        write(td, self.received_stamp_key, stamp)
        write(td, self.age_key, age)
        if noisy is not None:
            write(td, self.noisy_age_key, noisy)
        if offset is not None:
            write(td, self.noisy_age_offset_key, offset)
        return td

    def _state_keys(self) -> list[NestedKey]:
        state = [self.out_keys[0], self.received_stamp_key]
        return state + ([self.noisy_age_offset_key] if self.noisy_age_offset_key else [])

    def _prepare_generator(self, device: torch.device, full_reset: bool) -> None:
        """A generator on ``device``; with ``seed=None`` re-seeded from torch's global RNG
        at a full reset (see :meth:`_follow_torch_seed`)."""
        generator = self.generator
        if generator is None or generator.device != device:
            self.generator = seeded_generator(device, self._seed)
            self._seed_epoch = torch_seed_epoch()
            self._noise.discard()
        else:
            self._follow_torch_seed(now=full_reset)

    def _follow_torch_seed(self, now: bool = False) -> None:
        """``seed=None``: re-seed the generator from torch's global RNG ``now`` (a full
        reset), or when ``torch.manual_seed`` has re-seeded that RNG since it last did
        (:func:`laa_rl.network.seeding.torch_seed_epoch`)."""
        if self._seed is None and (now or torch_seed_epoch() != self._seed_epoch):
            self.generator.manual_seed(seed_from_global_rng())
            self._seed_epoch = torch_seed_epoch()
            self._noise.discard()

    # --------------------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.parent is not None:
            _ = self.reset_key  # a nested one is refused here, before any reset
        hint = f"pass in_keys=[<the measurement key>] ({ORDER_HINT})"
        measurement_spec = require_spec(observation_spec, self.in_keys[0], "AgeTransform", hint)
        for key in (self.slot_key, self.delivered_stamp_key, self.delivered_measurement_key):
            require_spec(observation_spec, key, "AgeTransform", ORDER_HINT)
        batch, device = observation_spec.shape, observation_spec.device
        layout = self._set_layout(measurement_spec.shape[len(batch) :], measurement_spec.dtype)
        for key in (self.received_key, self.fresh_key):
            observation_spec[key] = Categorical(
                2, shape=(*batch, 1), dtype=torch.bool, device=device
            )
        for key, spec in self._state_specs(observation_spec).items():
            observation_spec[key] = spec
        age_spec = group_specs(batch, device, layout.age_dtype)["age"]
        for key in (self.age_key, self.noisy_age_key):
            if key is not None:
                observation_spec[key] = age_spec.clone()
        return observation_spec

    def _state_specs(self, observation_spec: Composite) -> dict:
        measurement_spec = observation_spec[self.in_keys[0]]
        batch, device = observation_spec.shape, observation_spec.device
        specs = group_specs(batch, device, float_dtype(measurement_spec.dtype))
        state = {self.out_keys[0]: measurement_spec.clone()}
        state[self.received_stamp_key] = specs["stamp"]
        if self.noisy_age_offset_key is not None:
            state[self.noisy_age_offset_key] = specs["offset"]
        return state

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        observation_spec = self.parent.output_spec["full_observation_spec"]
        if input_spec.get("full_state_spec", None) is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        hint = f"pass in_keys=[<the measurement key>] ({ORDER_HINT})"
        require_spec(observation_spec, self.in_keys[0], "AgeTransform", hint)
        for key, spec in self._state_specs(observation_spec).items():
            input_spec["full_state_spec", key] = spec
        return input_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(FORWARD_ERROR.format(type(self).__name__))
