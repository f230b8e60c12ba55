env:
  name: swarm
  num_fish: 25
  speed: 3.0
  dt: 0.1
  max_turn_deg: 4.0
  repulsion_radius: 0.6
  orientation_width: 2.0
  attraction_width: 15.0
  field_of_view: 4.49
  noise: von_mises
  noise_kappa: 400.0
  episode_length: 1000
  num_neighbours: 24
  reward: global
  init_radius_factor: 0.1
  max_init_tries: 8
train:
  total_steps: 5000000
  num_envs: 1
  log_every: 50000
  checkpoint_every: 1000000
  seed: 0
  updates_per_step: 1.0
  keep_checkpoints: 1
  tensorboard: false
  progress: true
  eval_episodes: 2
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
  learning_rate: 0.0001
  adam_b1: 0.9
  adam_b2: 0.999
  adam_eps: 1.0e-08
  distribution: clipped_normal
  initial_std: 0.5
  log_rho_clip: 7.0
networks:
  policy_width: 128
  policy_depth: 2
  reward_width: 64
  reward_depth: 2
  output_scale: 0.001
gcl:
  enabled: true
  demos: data/swarm_milling_24_neighbours.npz
  demo_episodes: 50
  demo_min_rotation: 0.8
  demo_seed: 0
  reward_input: state
  reward_every: 1000
  demo_batch: 16
  background_batch: 16
  background_size: 512
  pooling: full
  learning_rate: 0.0001
  weight_temperature: 1000.0
  weight_decay: 0.0
  adam_b1: 0.9
  adam_b2: 0.999
  adam_eps: 1.0e-08
  refresh_chunk: 4096
reward:
  from: null
  seed: 0
  step: null
