# @package _global_
# The paper's planar3 values of the fields whose planar3 default departs from them (preset=paper).
task:
  cost:
    w4: 10.0   # stage sqrt-distance weight (the default: 1000)
