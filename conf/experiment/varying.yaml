# @package _global_
# Time-varying network (paper section VI.D): each training episode draws q log-uniform in
# (1e-2, 1) and p log-uniform in (1e-3, q); the model is tested on the paper's six fixed
# settings.
defaults:
  - override /network: varying
eval:
  networks:
    - {mode: fixed, p: 0.01, q: 0.3}
    - {mode: fixed, p: 0.1, q: 0.3}
    - {mode: fixed, p: 0.297, q: 0.3}
    - {mode: fixed, p: 0.01, q: 0.5}
    - {mode: fixed, p: 0.3, q: 0.5}
    - {mode: fixed, p: 0.499, q: 0.5}
