# @package _global_
# planar3_authors already is the authors' scenario (their public iros2018 code, which differs from
# the paper's stated numbers: docs/authors_scenario.md): preset=paper leaves its task as it is and
# changes only the algorithm and dynamics settings (conf/preset/paper.yaml). This file undoes the
# two task fields conf/preset/paper.yaml sets for every task, and restates the final-step weights
# literally (algo=trajopt sets them to the stage weights), all to conf/task/planar3_authors.yaml's values.
task:
  yaw: unwrapped                   # conf/preset/paper.yaml: wrapped; see conf/task/planar3_authors.yaml
  cost:
    g_weights: [1.0, 1.0, 1.0e-4]  # conf/preset/paper.yaml: null (used by target_kind rho only)
    w1: 1.001e5
    w2: 250.25
    w3: 2.002e6                    # authors: their final safe 2e6 + stage 2e3 at T-1
