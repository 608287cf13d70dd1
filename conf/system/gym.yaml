# Any gymnasium env id as a system: scripts/run.py system=gym system.env_name=MountainCarContinuous-v0
# laa_rl.systems.gym.gym_system makes num_envs copies in gymnasium's SyncVectorEnv (one process),
# its time limit lifted (laa-rl's episodes are slot counts). The measurement is the env's
# observation with the previous action appended, y(t) = [x(t), u(t-1)] (docs/systems.md).
_target_: laa_rl.systems.gym.gym_system
env_name: Pendulum-v1
name: ${.env_name}
# left out, laa-rl's defaults apply: components obs_0.., no angle or translation-invariant
# components, the hold and extrapolation baselines, no minimum training-episode length
# (docs/systems.md)
