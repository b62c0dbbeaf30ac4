# @package algo
# The default. Mild relative bounds (dgps/algo/dualist_bounds.py): the dualist update must end with KL to g at most
# 0.95 times, and KL to b at least 1.05 times, what the plain MDGPS step reaches, with g and b
# that step re-centred on the best / worst sample. The solver's tolerance is 2 % (algo.kl_tol;
# 10 % elsewhere), so that a 5 % bound acts instead of counting as met by the plain step. How
# often each constraint acts and what it does to learning speed and safety: RESULTS.md, "Do the
# dualist constraints act?" and "Claim by claim" (bounds "mild").
dualist_bounds: relative
good_bad_model: local
chi_rel: 0.95
xi_rel: 1.05
kl_tol: 0.02
max_omega: 1.0e4
max_nu: 1.0e4
