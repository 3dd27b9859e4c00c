name: bench-cpu-table
tasks:
- btm
- rt
- oa
- glt
- ll
policies:
- mpd
- beso
- dp_t
- dp_c
seeds:
- 0
- 1
- 2
num_demos:
- null
presets:
- cpu
overrides:
  train.eval_every: 1000
  train.eval_episodes: 48
eval:
  episodes: 100
  reset_seed: 5000
  checkpoints:
  - best
  - last
  workers: 1
  control_hz: null
  latency_calls: 200
data:
  oa: /work/shared/data/obstacle_avoidance
record: {}
