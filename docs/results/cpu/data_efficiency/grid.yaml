name: bench-cpu-data-efficiency
tasks:
- btm
policies:
- mpd
- dp_t
- beso
- dp_c
seeds:
- 0
num_demos:
- 30
- 60
- 90
- 120
- 150
- 200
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
data: {}
record:
  btm: 200
