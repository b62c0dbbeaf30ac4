# B-MDGPS: MDGPS plus the lower KL bound to the bad distribution (paper eq. 12 only).
name: bmdgps
use_good: false
use_bad: true
drop_worst: 0
