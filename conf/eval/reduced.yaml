# Reduced budget for the paper's experiments: the paper's 200 episodes, 4000 slots each
# (1/10 of the paper's 40000): about a tenth of eval=paper's time (see conf/eval/paper.yaml).
defaults:
  - quick
  - _self_
num_episodes: 200
episode_len: 4000
