# Training-loop settings per profile (fields of mpdiff.train.TrainConfig); tasks.yaml may refine them per task.
# paper: the authors trained 3000 epochs (about 48k optimiser steps on obstacle avoidance, reference-mpd.md
#        §3.3); cpu: a budget for 2 cores; tiny: tests and smoke runs.
paper:
  steps: 50000
  val_every: 1000
  checkpoint_every: 1000
cpu:
  steps: 5000
  val_every: 500
  checkpoint_every: 500
tiny:
  steps: 200
  log_every: 10
  val_every: 100
  checkpoint_every: 100
  deviation_windows: 64
