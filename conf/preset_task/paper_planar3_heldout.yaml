# @package _global_
# planar3_heldout is planar3 with other conditions: the same paper values.
defaults:
  - paper_planar3
