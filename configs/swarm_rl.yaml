# Forward swarm RL with the known global rotation reward and the paper's policy hyper-parameters
# (SPEC 3; where the paper and the authors' swarm script differ, the paper's value is used:
# c0 = 4 (script: 5), A = 0 (script: 5e-8)). One environment of 25 fish, as in the paper.
env:
  name: swarm
  num_fish: 25
  episode_length: 1000
  reward: global
train:
  total_steps: 3000000
  num_envs: 1
  log_every: 50000
  checkpoint_every: 500000
  updates_per_step: 1.0
replay:
  capacity: 262144
  start_size: 131072
  refresh_every: 500
vracer:
  gamma: 0.995
  batch_size: 128
  cutoff: 4.0
  target_off_policy: 0.1
  beta: 0.3
  annealing: 0.0
  learning_rate: 1.0e-4
  distribution: clipped_normal
  initial_std: 0.5
networks:
  policy_width: 128
  policy_depth: 2
