name: bench-cpu-data-efficiency
tasks:
- btm
num_demos:
- 30
- 60
- 90
- 120
- 150
- 200
record:
  btm: 200
data: {}
policies:
- mpd
seeds:
- 0
preset: cpu
overrides:
  train.eval_every: 1000
  train.eval_episodes: 48
eval:
  episodes: 100
  checkpoints:
  - best
  - last
  latency_calls: 200
