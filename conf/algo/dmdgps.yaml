# D-MDGPS (the paper's method): stay close to the good distribution, far from the bad one.
name: dmdgps
use_good: true
use_bad: true
drop_worst: 0
