# MDGPS: KL bound to the linearized global policy only.
name: mdgps
use_good: false
use_bad: false
drop_worst: 0
