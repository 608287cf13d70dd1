"""Any gymnasium env id as a laa-rl system (``conf/system/gym.yaml``).

:func:`gym_system` returns TorchRL's ``GymWrapper`` over gymnasium's ``SyncVectorEnv``
(``num_envs`` copies stepping in this process: TorchRL's ``GymEnv(num_envs=...)`` would
start one process per copy), seeded. laa-rl's episodes are slot counts
(``train.episode_len``, ``eval.episode_len``), so the env's own time limit is lifted
(``max_episode_steps``, default a limit no run reaches) and an env that terminates (a
cartpole that falls) is restarted by gymnasium's vector env in the same step
(``AutoresetMode.SAME_STEP``, which TorchRL's wrapper supports); the
estimators see that restart as a jump of the observation, as they would on a real plant.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from torchrl.envs import EnvBase, GymWrapper

from laa_rl.checks import closest

#: the default time limit: none of laa-rl's episodes reaches it
NO_TIME_LIMIT = 2**31 - 1


def gym_system(
    env_name: str = "Pendulum-v1",
    *,
    num_envs: int = 1,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    max_episode_steps: int = NO_TIME_LIMIT,
    **gym_kwargs,
) -> EnvBase:
    """``num_envs`` copies of ``gymnasium.make(env_name)`` as one TorchRL env ``[num_envs]``.

    Args:
        env_name: a gymnasium id, e.g. ``"Pendulum-v1"``, ``"MountainCarContinuous-v0"``.
        num_envs: copies in gymnasium's vector env (the batch ``[num_envs]``).
        seed: TorchRL's ``set_seed`` (the copies get ``seed``, ``seed + 1``, ...).
        device: of the tensors TorchRL returns.
        max_episode_steps: the time limit of each copy, slots.
        **gym_kwargs: passed to ``gymnasium.make`` (e.g. ``g: 9.81`` for the pendulum).
    """
    if not isinstance(env_name, str) or not env_name:
        raise ValueError(f"system.env_name={env_name!r} must be a gymnasium id, e.g. Pendulum-v1")
    if env_name not in gym.registry:
        known = sorted(gym.registry)
        raise ValueError(
            f"system.env_name={env_name!r} is not a registered gymnasium id"
            f"{closest(env_name, known)}"
        )

    def make_one() -> gym.Env:
        return gym.make(env_name, max_episode_steps=max_episode_steps, **gym_kwargs)

    vector = gym.vector.SyncVectorEnv(
        [make_one] * num_envs, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    env = GymWrapper(vector, device=device)
    if seed is not None:
        env.set_seed(int(seed))
    return env
