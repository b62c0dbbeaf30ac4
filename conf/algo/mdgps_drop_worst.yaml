# "MDGPS no k/N worst": drop the k worst samples per condition from the supervised step.
name: mdgps_drop_worst
use_good: false
use_bad: false
drop_worst: 1
