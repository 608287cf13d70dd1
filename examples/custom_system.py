"""A system of your own, trained and scored by laa-rl's job without touching laa_rl/.

A damped oscillator ``x'' = -omega^2 x - 2 zeta omega x' + u`` (position m, velocity m/s,
force per unit mass u in [-force_max, force_max] m/s^2), integrated exactly over each slot of
``dt`` seconds for a held u, with Gaussian process noise. It is a plain TorchRL ``EnvBase``
batched over ``num_envs``: laa-rl calls it with ``num_envs``, ``seed``, ``device`` and
``dtype`` (the names its signature takes) plus the keys of its config,
``examples/conf/system/damped_oscillator.yaml``, and reads its ``observation``; the
measurement ``y(t) = [x(t), x'(t), u(t-1)]`` is laa-rl's. Run it (from the repository root)::

    PYTHONPATH=examples python scripts/run.py --config-dir examples/conf system=damped_oscillator

``PYTHONPATH=examples`` makes ``custom_system`` importable; ``--config-dir`` puts
``examples/conf`` on Hydra's search path beside ``conf/`` (docs/systems.md).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class DampedOscillatorEnv(EnvBase):
    """A batch of ``num_envs`` damped oscillators driven by a bounded force.

    Args:
        num_envs: oscillators side by side (the batch).
        seed: of the env's own generator (initial states, process noise).
        device, dtype: of every tensor.
        omega: natural frequency, rad/s.
        zeta: damping ratio (0 <= zeta < 1: underdamped).
        dt: slot length, s.
        force_max: bound of the force per unit mass, m/s^2.
        noise_std: standard deviation of the velocity noise per slot, m/s.
    """

    batch_locked = True

    def __init__(
        self,
        num_envs: int = 1,
        *,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        omega: float = 2.0,
        zeta: float = 0.1,
        dt: float = 0.05,
        force_max: float = 2.0,
        noise_std: float = 0.01,
    ) -> None:
        if not (omega > 0 and 0 <= zeta < 1 and dt > 0 and force_max > 0 and noise_std >= 0):
            raise ValueError(
                f"need omega > 0, 0 <= zeta < 1, dt > 0, force_max > 0, noise_std >= 0; got "
                f"omega={omega}, zeta={zeta}, dt={dt}, force_max={force_max}, "
                f"noise_std={noise_std}"
            )
        super().__init__(device=device, batch_size=(num_envs,))
        self.dtype, self.noise_std = dtype, float(noise_std)
        self.F, self.B = self.transition(omega, zeta, dt, dtype=dtype)
        batch = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*batch, 2), dtype=dtype, device=self.device),
            shape=batch,
        )
        self.action_spec = Bounded(
            -force_max, force_max, shape=(*batch, 1), dtype=dtype, device=self.device
        )
        self.reward_spec = Unbounded(shape=(*batch, 1), dtype=dtype, device=self.device)
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=self.device),
            shape=batch,
        )
        self._state = torch.zeros((*batch, 2), dtype=dtype, device=self.device)
        self.set_seed(0 if seed is None else seed)

    @staticmethod
    def transition(
        omega: float, zeta: float, dt: float, *, dtype: torch.dtype = torch.float64
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(F, B)`` of ``x(t + dt) = F x(t) + B u`` for a u held over the slot (the matrix
        exponential of ``[[0, 1], [-omega^2, -2 zeta omega]]``, by ``torch.linalg.matrix_exp``)."""
        a = torch.tensor([[0.0, 1.0, 0.0], [-(omega**2), -2 * zeta * omega, 1.0], [0, 0, 0]])
        phi = torch.linalg.matrix_exp(a.double() * dt).to(dtype)
        return phi[:2, :2], phi[:2, 2:]

    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator(device=self.device).manual_seed(int(seed or 0))

    def _draw(self, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.randn(shape, generator=self.rng, dtype=self.dtype, device=self.device)

    def _output(self) -> TensorDict:
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": self._state.clone(),
                "reward": torch.zeros((*self.batch_size, 1), dtype=self.dtype),
                "done": false,
                "terminated": false.clone(),
            },
            batch_size=self.batch_size,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        fresh = self._draw(self._state.shape) * torch.tensor([1.0, 2.0], dtype=self.dtype)
        if reset is None:
            self._state = fresh
        else:
            self._state = torch.where(reset.reshape(-1, 1), fresh, self._state)
        out = self._output()
        out.pop("reward")
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        u = tensordict.get("action").to(self.dtype)
        noise = self._draw(self._state.shape) * self.noise_std
        noise[..., 0] = 0.0  # the noise drives the velocity only
        self._state = self._state @ self.F.T + u @ self.B.T + noise
        return self._output()
