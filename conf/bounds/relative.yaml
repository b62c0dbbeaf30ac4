# @package algo
# Not the default (conf/bounds/mild.yaml is): these bounds act, and slow learning (RESULTS.md).
# Bounds relative to the plain MDGPS step (dgps/algo/dualist_bounds.py): the dualist update must end
# with KL to g at most chi_rel times, and KL to b at least xi_rel times, what MDGPS alone would
# reach, so that both bind by construction. g and b are that plain MDGPS step re-centred on the
# best / worst sample (its gains and covariance), so that the KLs measure only how far its mean
# action is from the sample's. The caps are wide enough (eta is 10-1e4 on planar3) for the bounds to be met.
# chi_rel and xi_rel lie beyond the solver's 10 % tolerance, so that "met" means moved.
dualist_bounds: relative
good_bad_model: local
chi_rel: 0.85
xi_rel: 1.15
max_omega: 1.0e4
max_nu: 1.0e4
