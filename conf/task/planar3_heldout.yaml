# planar3 with targets and obstacles of its own, drawn from the region of the paper's four
# (RESULTS.md, "Learning": the defaults must not be tuned to the paper's conditions). Drawn with
# numpy's default_rng(2026): target x ~ U(0.2, 0.65), y ~ U(0.45, 0.72) m, yaw ~ U(50, 98) deg,
# obstacle x ~ U(0.655, 0.696), y ~ U(-0.093, -0.013) m, kept when the wrist (0.195 m behind
# the target along its yaw) is 0.1-0.6 m from the base and the target at least 0.4 m from the
# obstacle; the first four are the training conditions, the fifth the test condition.
defaults:
  - planar3
  - _self_
name: planar3_heldout
train:
  - {q0: [-90.0, 20.0, 2.0], target: [0.281, 0.623, 72.4], obstacle: [0.670, -0.065]}
  - {q0: [-90.0, 20.0, 2.0], target: [0.437, 0.566, 81.8], obstacle: [0.656, -0.057]}
  - {q0: [-90.0, 20.0, 2.0], target: [0.364, 0.503, 78.6], obstacle: [0.673, -0.069]}
  - {q0: [-90.0, 20.0, 2.0], target: [0.294, 0.686, 88.3], obstacle: [0.680, -0.065]}
test:
  - {q0: [-90.0, 20.0, 2.0], target: [0.513, 0.535, 62.6], obstacle: [0.684, -0.075]}
