"""``AgeTransform``: the estimator's last received measurement and its age of information.

Reads what :class:`~laa_rl.transforms.NetworkTransform` delivered in this slot and keeps,
per env, the freshest measurement received so far, ``y~(t)``, and its age
``Delta(t) = t - U_t`` per group (``[..., 0]`` the state part, ``measurement[...,
:target_dim]``; ``[..., 1]`` the control part, ``measurement[..., target_dim:]``).

State in the tensordict
-----------------------
The transform is functional in its state, as TorchRL's ``StepCounter``: ``y~`` and the
stamps ``U_t`` are read from the root tensordict (slot ``t``) and written to ``"next"``
(slot ``t + 1``); they are also registered in the env's state spec, so batched envs
(``SerialEnv``/``ParallelEnv``) send them to their workers. Partial resets touch only the
reset envs. The module holds only the generator of the noisy age.

Noisy age (the paper's imperfect time synchronisation)
------------------------------------------------------
The paper motivates the noisy age by delay estimates (round-trip-time based time
synchronisation), so by default (``noisy_age_model="per_packet"``) the error belongs to a
packet: when a fresher packet is received in slot ``t`` with true delay ``D = t - U_t``,
its delay is estimated once as ``D_hat = max(0, D * V + N(0, (0.1 D)^2))``,
``V ~ Uniform(0, 2)``; from then on the estimated age grows by one per slot like the true
one, ``noisy_age(t') = D_hat + (t' - t) = age(t') + (D_hat - D)``, until the next
reception. One packet carries both groups, so both groups of one packet share one draw; in
known-control mode the control group has age 0 and noisy age 0. At reset the noisy age is 0.
The offset ``D_hat - D`` (per group, float) is the noisy age's state; it lives in the
tensordict with ``y~`` and the stamps. ``noisy_age_model="per_slot"`` is the paper's literal
model: ``noisy_age = Delta * V + N(0, (0.1 Delta)^2)`` redrawn independently per env, per
group and per slot from the current age (no state). Either way the estimate is clamped at
``>= 0`` (a negative age carries no meaning) and is a separate key: the true age and the
ground truth are never altered, so an estimator can be fed either (``"age"`` or
``"noisy_age"``); the No-Age ablation is an estimator that reads neither.
``noisy_age=False`` omits the key (and its random draws) for speed.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from laa_rl import keys
from laa_rl.transforms.network import (
    FORWARD_ERROR,
    INT64_MAX,
    make_generator,
    reset_mask,
    single_reset_key,
)

NOISY_AGE_MODELS = ("per_packet", "per_slot")


class AgeTransform(Transform):
    """Last received measurement ``y~(t)``, its stamps and (true, noisy) age per group.

    In every slot (after the network's delivery): if a packet was delivered with a stamp
    fresher than the held one, ``y~`` becomes its payload and the stamps its stamp;
    otherwise ``y~`` is held and the age grows by one. At reset ``y~(0) = y(0)``, stamps 0,
    ages 0 and ``received`` False (no packet).

    Args:
        measurement_key: the system's measurement ``y(t)`` (read at reset, and every slot in
            known-control mode). Defaults to ``"measurement"``.
        target_dim: split index: ``measurement[..., :target_dim]`` is the state group,
            the rest the control group. ``None``: the base env's ``target_dim`` attribute
            if it has one, else the whole measurement (an empty control group, whose age
            then follows the state group).

    Keyword Args:
        known_control: the estimator knows the control: the control part of ``y~`` is the
            current measurement's (``u(t-1)``), with stamp ``t`` and age 0.
        noisy_age: also write ``noisy_age_key`` (default True).
        noisy_age_model: ``"per_packet"`` (default: one delay-estimate error per received
            packet, then growing by one a slot) or ``"per_slot"`` (a fresh draw every slot
            from the current age); see the module docstring.
        noise_scale_high: upper end of the uniform scale ``V`` (paper: 2).
        noise_std_fraction: std of the additive Gaussian as a fraction of the delay (per
            packet) or of the age (per slot) (paper: 0.1).
        seed: seed of the noisy-age generator (``None``: torch's global RNG); see
            :meth:`set_seed`.
        delivered_key, delivered_measurement_key, delivered_stamp_key, slot_key: inputs,
            written by ``NetworkTransform`` (defaults from :mod:`laa_rl.keys`).
        received_key, received_measurement_key, received_stamp_key, age_key,
        noisy_age_key, noisy_age_offset_key: outputs (defaults from :mod:`laa_rl.keys`);
            the offset ``noisy_age - age`` is written in the per-packet model only.
        reset_key: the partial-reset key; defaults to the parent env's only reset key.

    Writes: ``received`` bool ``[*B, 1]`` (a fresher packet arrived in this slot),
    ``received_measurement`` ``[*B, D]`` (``y~(t)``), ``received_stamp`` int64 ``[*B, 2]``,
    ``age`` ``[*B, 2]`` and ``noisy_age`` ``[*B, 2]`` (float, the measurement's dtype, in
    slots), and, per packet, ``noisy_age_offset`` ``[*B, 2]`` (its state).
    """

    invertible = False

    def __init__(
        self,
        measurement_key: NestedKey = keys.MEASUREMENT,
        target_dim: int | None = None,
        *,
        known_control: bool = False,
        noisy_age: bool = True,
        noisy_age_model: str = "per_packet",
        noise_scale_high: float = 2.0,
        noise_std_fraction: float = 0.1,
        seed: int | None = None,
        delivered_key: NestedKey = keys.DELIVERED,
        delivered_measurement_key: NestedKey = keys.DELIVERED_MEASUREMENT,
        delivered_stamp_key: NestedKey = keys.DELIVERED_STAMP,
        slot_key: NestedKey = keys.SLOT,
        received_key: NestedKey = keys.RECEIVED,
        received_measurement_key: NestedKey = keys.RECEIVED_MEASUREMENT,
        received_stamp_key: NestedKey = keys.RECEIVED_STAMP,
        age_key: NestedKey = keys.AGE,
        noisy_age_key: NestedKey = keys.NOISY_AGE,
        noisy_age_offset_key: NestedKey = keys.NOISY_AGE_OFFSET,
        reset_key: NestedKey | None = None,
    ) -> None:
        if target_dim is not None and (not isinstance(target_dim, int) or target_dim < 0):
            raise ValueError(f"target_dim must be an int >= 0 or None, got {target_dim!r}")
        if not noise_scale_high >= 0 or not noise_std_fraction >= 0:
            raise ValueError(
                "noise_scale_high and noise_std_fraction must be >= 0, got "
                f"{noise_scale_high!r} and {noise_std_fraction!r}"
            )
        if noisy_age_model not in NOISY_AGE_MODELS:
            raise ValueError(
                f"noisy_age_model must be one of {NOISY_AGE_MODELS}, got {noisy_age_model!r}"
            )
        self.measurement_key = measurement_key
        self.delivered_key, self.delivered_measurement_key = (
            delivered_key,
            delivered_measurement_key,
        )
        self.delivered_stamp_key, self.slot_key = delivered_stamp_key, slot_key
        self.received_key, self.received_measurement_key = received_key, received_measurement_key
        self.received_stamp_key, self.age_key = received_stamp_key, age_key
        self.noisy_age_key = noisy_age_key if noisy_age else None
        self.noisy_age_model = noisy_age_model
        per_packet = noisy_age and noisy_age_model == "per_packet"
        self.noisy_age_offset_key = noisy_age_offset_key if per_packet else None
        in_keys = [measurement_key, delivered_key, delivered_measurement_key]
        in_keys += [delivered_stamp_key, slot_key]
        out_keys = [received_key, received_measurement_key, received_stamp_key, age_key]
        out_keys += [noisy_age_key] if noisy_age else []
        out_keys += [noisy_age_offset_key] if per_packet else []
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self._target_dim = target_dim
        self.known_control = known_control
        self.noise_scale_high, self.noise_std_fraction = noise_scale_high, noise_std_fraction
        self._seed = seed
        self._reset_key = reset_key
        self.generator: torch.Generator | None = None

    # ------------------------------------------------------------------------- seeding
    def set_seed(self, seed: int | None) -> None:
        """Seed the noisy-age generator (rebuilt on the measurement's device at reset)."""
        self._seed = seed
        self.generator = None

    @property
    def reset_key(self) -> NestedKey:
        return single_reset_key(self, self._reset_key)

    def resolve_target_dim(self, measurement_dim: int) -> int:
        """The split index for a measurement of ``measurement_dim`` entries."""
        target_dim = self._target_dim
        if target_dim is None:
            base = getattr(self.parent, "base_env", None)
            target_dim = getattr(base, "target_dim", measurement_dim)
        if not 0 <= target_dim <= measurement_dim:
            raise ValueError(
                f"target_dim must lie in [0, {measurement_dim}] (the measurement size), "
                f"got {target_dim}"
            )
        return int(target_dim)

    # ------------------------------------------------------------------------ reset/step
    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        measurement = tensordict_reset.get(self.measurement_key)
        slot = tensordict_reset.get(self.slot_key)
        if self.generator is None or self.generator.device != measurement.device:
            self.generator = make_generator(measurement.device, self._seed)
        self._split = self.resolve_target_dim(measurement.shape[-1])
        fresh_stamp = slot.expand(*slot.shape[:-1], 2)
        received_measurement, stamp = measurement.clone(), fresh_stamp.clone()
        offset = None
        if self.noisy_age_offset_key is not None:
            offset = torch.zeros(
                stamp.shape, dtype=self._age_dtype(measurement), device=slot.device
            )
        mask = reset_mask(tensordict, self.reset_key)
        old_measurement = tensordict.get(self.received_measurement_key, None)
        old_stamp = tensordict.get(self.received_stamp_key, None)
        if mask is not None and old_measurement is not None and old_stamp is not None:
            keep = ~mask.unsqueeze(-1)  # partial reset: the other envs keep their state
            received_measurement = torch.where(keep, old_measurement, received_measurement)
            stamp = torch.where(keep, old_stamp, stamp)
            old_offset = None if offset is None else tensordict.get(self.noisy_age_offset_key, None)
            if old_offset is not None:
                offset = torch.where(keep, old_offset, offset)
        received = torch.zeros(slot.shape, dtype=torch.bool, device=slot.device)
        return self._write(tensordict_reset, received, received_measurement, stamp, slot, offset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        held = tensordict.get(self.received_measurement_key, None)
        held_stamp = tensordict.get(self.received_stamp_key, None)
        if held is None or held_stamp is None:
            raise KeyError(
                f"AgeTransform: {self.received_measurement_key!r} / "
                f"{self.received_stamp_key!r} missing from the root tensordict; step the "
                "tensordict returned by env.reset() (or step_mdp of the last step)"
            )
        delivered = next_tensordict.get(self.delivered_key)
        stamp_in = next_tensordict.get(self.delivered_stamp_key)
        slot = next_tensordict.get(self.slot_key)
        received = delivered & (stamp_in > held_stamp[..., :1])  # fresher than what we hold
        measurement = torch.where(
            received, next_tensordict.get(self.delivered_measurement_key), held
        )
        if self.known_control:
            state_stamp = torch.where(received, stamp_in, held_stamp[..., :1])
            stamp = torch.cat([state_stamp, slot], -1)
            control = next_tensordict.get(self.measurement_key)[..., self._split :]
            measurement = torch.cat([measurement[..., : self._split], control], -1)
        else:
            stamp = torch.where(received, stamp_in, held_stamp)
        offset = None
        if self.noisy_age_offset_key is not None:
            offset = self._packet_offset(tensordict, received, slot - stamp_in, measurement)
        return self._write(next_tensordict, received, measurement, stamp, slot, offset)

    def _packet_offset(
        self,
        tensordict: TensorDictBase,
        received: torch.Tensor,
        delay: torch.Tensor,
        measurement: torch.Tensor,
    ) -> torch.Tensor:
        """Per-packet model: the offset ``noisy_age - age`` ``[*B, 2]`` after this slot.

        A received packet of delay ``D`` gets ``D_hat - D`` with ``D_hat = max(0, D (V + f Z))``
        (one draw shared by both groups); otherwise the held offset is kept. In known-control
        mode the control group's offset stays 0.
        """
        held = tensordict.get(self.noisy_age_offset_key, None)
        if held is None:
            raise KeyError(
                f"AgeTransform: {self.noisy_age_offset_key!r} missing from the root "
                "tensordict; step the tensordict returned by env.reset() (or step_mdp of the "
                "last step)"
            )
        delay = delay.to(held.dtype)
        fresh = self._noisy(delay) - delay  # [*B, 1]: one draw per packet
        offset = torch.where(received, fresh, held)
        if self.known_control:
            offset = torch.cat([offset[..., :1], torch.zeros_like(offset[..., 1:])], -1)
        return offset

    def _write(
        self,
        td: TensorDictBase,
        received: torch.Tensor,
        measurement: torch.Tensor,
        stamp: torch.Tensor,
        slot: torch.Tensor,
        offset: torch.Tensor | None = None,
    ) -> TensorDictBase:
        age = (slot - stamp).to(self._age_dtype(measurement))
        td.set(self.received_key, received)
        td.set(self.received_measurement_key, measurement)
        td.set(self.received_stamp_key, stamp)
        td.set(self.age_key, age)
        if offset is not None:
            td.set(self.noisy_age_offset_key, offset)
            td.set(self.noisy_age_key, (age + offset).clamp_min_(0.0))
        elif self.noisy_age_key is not None:
            td.set(self.noisy_age_key, self._noisy(age))
        return td

    @staticmethod
    def _age_dtype(measurement: torch.Tensor) -> torch.dtype:
        return measurement.dtype

    def _noisy(self, age: torch.Tensor) -> torch.Tensor:
        """``age * U(0, high) + N(0, (fraction * age)^2)`` = ``age * (U + fraction * Z)``."""
        gen = self.generator
        z = torch.randn(age.shape, generator=gen, dtype=age.dtype, device=age.device)
        noise = torch.empty_like(age).uniform_(0.0, self.noise_scale_high, generator=gen)
        return noise.add_(z, alpha=self.noise_std_fraction).mul_(age).clamp_min_(0.0)

    # --------------------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        measurement_spec = observation_spec[self.measurement_key]
        self.resolve_target_dim(measurement_spec.shape[-1])  # validate early
        batch, device = observation_spec.shape, observation_spec.device
        dtype = measurement_spec.dtype
        observation_spec[self.received_key] = Categorical(
            2, shape=(*batch, 1), dtype=torch.bool, device=device
        )
        for key, spec in self._state_specs(observation_spec).items():
            observation_spec[key] = spec
        for key in (self.age_key, self.noisy_age_key):
            if key is not None:  # ages are >= 0, in slots
                observation_spec[key] = Unbounded(shape=(*batch, 2), dtype=dtype, device=device)
        return observation_spec

    def _state_specs(self, observation_spec: Composite) -> dict:
        measurement_spec = observation_spec[self.measurement_key]
        batch, device = observation_spec.shape, observation_spec.device
        stamp = Bounded(0, INT64_MAX, shape=(*batch, 2), dtype=torch.int64, device=device)
        specs = {
            self.received_measurement_key: measurement_spec.clone(),
            self.received_stamp_key: stamp,
        }
        if self.noisy_age_offset_key is not None:  # noisy_age - age >= -age: unbounded
            specs[self.noisy_age_offset_key] = Unbounded(
                shape=(*batch, 2), dtype=measurement_spec.dtype, device=device
            )
        return specs

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        observation_spec = self.parent.output_spec["full_observation_spec"]
        if input_spec.get("full_state_spec", None) is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        for key, spec in self._state_specs(observation_spec).items():
            input_spec["full_state_spec", key] = spec
        return input_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(FORWARD_ERROR.format(type(self).__name__))
