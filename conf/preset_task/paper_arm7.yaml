# @package _global_
# arm7's cost is the paper's; only the final-step weights are restated here, literally, because
# algo=trajopt sets them to the stage weights (preset=paper).
task:
  cost:
    w1: 300.0
    w2: 300.0
    w3: 500.0
