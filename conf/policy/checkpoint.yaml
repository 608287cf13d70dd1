# A trained controller drives the system: a policy module saved with torch.save(module, path)
# (or the entry `key` of a saved dict), e.g.
#   scripts/run.py system=pendulum policy=checkpoint policy.path=actor.pt
_target_: laa_rl.factories.load_policy
path: ???
key: null
