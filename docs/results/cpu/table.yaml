name: bench-cpu-table
tasks:
- btm
num_demos:
- null
data: {}
record: {}
policies:
- mpd
- beso
- dp_t
- dp_c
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
