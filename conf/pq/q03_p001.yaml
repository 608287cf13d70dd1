# @package network
# The paper's fixed setting p=0.01, q=0.3 (use with -m +pq='glob(*)').
mode: fixed
p: 0.01
q: 0.3
