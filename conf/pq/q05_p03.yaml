# @package network
# The paper's fixed setting p=0.3, q=0.5 (use with -m +pq='glob(*)').
mode: fixed
p: 0.3
q: 0.5
