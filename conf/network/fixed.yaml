# FCFS Geo/Geo/1 network with fixed arrival p and service q (0 < p < q <= 1, or q = 1 with
# any p: every packet delivered in its own slot).
mode: fixed
p: 0.1
q: 0.3
