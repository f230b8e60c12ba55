# CPU-sized forward swarm RL (global rotation reward): a few minutes on 2 cores.
env:
  name: swarm
  num_fish: 10
  episode_length: 200
  reward: global
train:
  total_steps: 20000
  num_envs: 4
  log_every: 2000
  checkpoint_every: 10000
  updates_per_step: 0.25
replay:
  capacity: 16000
  start_size: 4000
  refresh_every: 200
vracer:
  batch_size: 64
