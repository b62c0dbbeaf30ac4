# @package _global_
# The project's defaults: the paper's task, cost weights and sample budget, with the departures
# listed in RESULTS.md ("differences"), each a field whose paper value `preset=paper` restores.
