# @package algo
# The authors' bound values held fixed: chi = 0.4 and xi = 60 nats per step (times T) at every
# iteration, g and b open loop with covariance 0.03 I, multipliers capped at omega <= 0.1 and nu <= 2.
# This is the project's first reading of the paper's constant bounds, NOT the authors' scheme: their
# code rescales chi and xi every iteration (conf/bounds/authors_scaled.yaml, preset=authors;
# docs/authors_scenario.md 2.4). Held fixed, the good bound is out of reach and the bad one mostly
# slack (dgps/algo/dualist_bounds.py; RESULTS.md, "Do the dualist constraints act?").
# preset=paper sets them too. Not the default (conf/bounds/mild.yaml is).
dualist_bounds: fixed
good_bad_model: open_loop
good_bad_cov: 0.03
chi: 0.4
xi: 60.0
max_omega: 0.1
max_nu: 2.0
