# @package algo
# Relative bounds (bounds/relative.yaml) whose factors adapt per condition to what each update
# brought: where the samples' mean cost fell after an update whose constraint was active, its
# gap (1 - chi_rel, xi_rel - 1) widens by adapt_factor; where it rose, the gap narrows.
# Not recommended: on planar3 the gaps widen on nearly every (improving) iteration and both
# variants learn far slower (RESULTS.md, "The adaptive bounds").
dualist_bounds: adaptive
good_bad_model: local
chi_rel: 0.85
xi_rel: 1.15
adapt_factor: 1.5
max_omega: 1.0e4
max_nu: 1.0e4
