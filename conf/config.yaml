# Main config: D-MDGPS on the planar arm with dynamics fitted from samples.
# Schema and ranges: dgps/config.py. Override anything on the command line, e.g.
#   python -m dgps.train algo=mdgps seed=3 iterations=20 horizon=200
defaults:
  - task: planar3
  - algo: dmdgps
  - dynamics: fitted
  - _self_

seed: 0
iterations: 50
samples: 6        # per condition per iteration
horizon: 500      # T (15 s at dt = 0.03)
device: cpu
record: true      # write rollouts.rrd
spawn_viewer: false
record_stride: 5
figures: true
progress: true
checkpoint_every: 1
resume: null

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${task.name}_${algo.name}_${dynamics.kind}_s${seed}
  sweep:
    dir: runs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${task.name}_${algo.name}_${dynamics.kind}_s${seed}
  job:
    chdir: false
