# FCFS Geo/Geo/1 network with fixed arrival p and service q (0 < p < q <= 1).
mode: fixed
p: 0.1
q: 0.3
