"""The noisy age of :class:`~laa_rl.transforms.AgeTransform` (imperfect time synchronisation).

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
group and per slot from the current age (no state). Either way the estimate is ``>= 0`` (a
negative age carries no meaning) and is a separate key: the true age and the ground truth
are never altered, so an estimator can be fed either (``"age"`` or ``"noisy_age"``); the
No-Age ablation is an estimator that reads neither.

The factors ``max(0, V + 0.1 Z)`` are drawn in blocks of slots (:func:`noise_block_slots`):
one ``torch.rand`` and one ``torch.randn`` serve the next ``K`` slots (:class:`NoiseFactors`).
"""

from __future__ import annotations

import torch

#: about how many noise draws one block makes (see :func:`noise_block_slots`)
NOISE_BLOCK_NUMBERS = 16384
#: the most slots one block of noise draws serves
MAX_NOISE_BLOCK_SLOTS = 256


def noise_block_slots(draws_per_slot: int) -> int:
    """Slots served by one block of noise draws, for ``draws_per_slot`` draws a slot."""
    return max(1, min(MAX_NOISE_BLOCK_SLOTS, NOISE_BLOCK_NUMBERS // max(1, draws_per_slot)))


class NoiseFactors:
    """A block of pending noise factors and the index of the next one.

    Each slot's factor is ``max(0, V + f Z)`` with ``V ~ U(0, scale_high)``,
    ``Z ~ N(0, 1)`` and ``f = std_fraction`` (per slot: the noisy age is ``age * factor``),
    or that minus one (per packet: the offset is ``delay * factor``). A plain object, not
    an ``nn.Module``: its block is pending draws, not a buffer, and the transform saves it
    in its extra state.
    """

    def __init__(
        self,
        scale_high: float,
        std_fraction: float,
        minus_one: bool,
        block: torch.Tensor | None = None,
        pos: int = 0,
    ) -> None:
        self.scale_high, self.std_fraction, self.minus_one = scale_high, std_fraction, minus_one
        self.block, self.pos = block, pos

    def copy(self) -> NoiseFactors:
        """An independent copy (the pending block cloned)."""
        block = None if self.block is None else self.block.clone()
        return NoiseFactors(self.scale_high, self.std_fraction, self.minus_one, block, self.pos)

    def discard(self) -> None:
        """Drop the pending block (the next slot draws a new one)."""
        self.block, self.pos = None, 0

    def packet_offset(
        self,
        age: torch.Tensor,
        received: torch.Tensor,
        held_offset: torch.Tensor,
        generator: torch.Generator,
    ) -> torch.Tensor:
        """Per packet: the offset ``noisy_age - age`` after this slot, ``age.shape``.

        At a reception ``age = D``, the packet's delay (both groups; 0 for a known
        control), and ``offset = max(0, D (V + f Z)) - D = D (max(0, V + f Z) - 1)``, so
        ``noisy_age = age + offset >= 0``; otherwise the held offset. One factor per env
        (``received.shape``) serves both groups.
        """
        factor = self.next(received.shape, generator, age.dtype)
        return torch.where(received, age * factor, held_offset)

    def slot_noisy_age(self, age: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Per slot: ``age * max(0, V + f Z)``, a fresh factor per env and group."""
        return age * self.next(age.shape, generator, age.dtype)

    def next(self, shape: torch.Size, generator: torch.Generator, dtype: torch.dtype):
        """This slot's factors, ``shape``, from the block (a new block when it is used up
        or the shape changes)."""
        block = self.block
        if block is None or self.pos == block.shape[0] or block.shape[1:] != shape:
            block = self.block = self.draw(shape, generator, dtype)
            self.pos = 0
        self.pos += 1
        return block[self.pos - 1]

    def draw(
        self, shape: torch.Size, generator: torch.Generator, dtype: torch.dtype
    ) -> torch.Tensor:
        """``K`` slots of factors ``[K, *shape]`` (``K`` uniforms, then ``K`` normals)."""
        block = (noise_block_slots(shape.numel()), *shape)
        device = generator.device
        uniform = torch.rand(block, generator=generator, dtype=dtype, device=device)
        normal = torch.randn(block, generator=generator, dtype=dtype, device=device)
        factor = uniform.mul_(self.scale_high).add_(normal, alpha=self.std_fraction)
        factor.clamp_min_(0.0)
        return factor.sub_(1.0) if self.minus_one else factor
