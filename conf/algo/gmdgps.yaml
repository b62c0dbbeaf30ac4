# G-MDGPS (ours: an ablation, not in the paper): MDGPS plus the upper KL bound to the good
# distribution only (paper eq. 11 without eq. 12), the counterpart of B-MDGPS.
name: gmdgps
use_good: true
use_bad: false
drop_worst: 0
