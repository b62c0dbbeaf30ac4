# @package algo
# The authors' dualist bounds, literally: chi = 0.4 and xi = 60 nats per step, g and b open loop
# with covariance 0.03 I, multipliers capped at omega <= 0.1 and nu <= 2. On both tasks they do not
# act (the good bound is out of reach, the bad one slack: dgps/algo/dualist_bounds.py, RESULTS.md).
# preset=paper sets them too. Not the default (conf/bounds/mild.yaml is).
dualist_bounds: fixed
good_bad_model: open_loop
good_bad_cov: 0.03
chi: 0.4
xi: 60.0
max_omega: 0.1
max_nu: 2.0
