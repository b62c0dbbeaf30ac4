# @package _global_
# The paper's planar3 values of the fields whose planar3 default departs from them (preset=paper).
task:
  cost:
    w4: 10.0   # stage sqrt-distance weight (the default: 1000)
    # the final-step weights, literally (algo=trajopt sets them to the stage weights)
    w1: 1.0e4
    w2: 50.0
    w3: 2.0e6
