env:
  name: swarm
  num_fish: 10
  speed: 3.0
  dt: 0.1
  max_turn_deg: 4.0
  repulsion_radius: 0.6
  orientation_width: 2.0
  attraction_width: 15.0
  field_of_view: 4.49
  noise: von_mises
  noise_kappa: 400.0
  episode_length: 200
  num_neighbours: 9
  reward: global
  init_radius_factor: 0.1
  max_init_tries: 8
train:
  total_steps: 800000
  num_envs: 4
  log_every: 50000
  checkpoint_every: 400000
  seed: 16
  updates_per_step: 0.25
  keep_checkpoints: 3
  tensorboard: false
  progress: true
  eval_episodes: 2
  scan_unroll: 1
replay:
  capacity: 16000
  start_size: 4000
  refresh_every: 200
vracer:
  gamma: 0.995
  batch_size: 64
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
  mean_penalty: 0.0
networks:
  policy_width: 128
  policy_depth: 2
  reward_width: 64
  reward_depth: 2
  output_scale: 0.001
  policy_encoder: mlp
  reward_encoder: mlp
  encoder_width: 64
  encoder_depth: 2
gcl:
  enabled: false
  demos: data/quickstart_demos_9_neighbours.npz
  demo_episodes: 10
  demo_min_rotation: 0.6
  demo_seed: 0
  negatives: runs/neg22/hard70.npz
  negative_batch: 16
  reward_input: state
  policy_reward: own
  reward_every: 1000
  freeze_after: 600000
  reward_steps: 1
  demo_batch: 16
  background_batch: 16
  background_size: 100
  pooling: full
  learning_rate: 0.001
  weight_temperature: 200.0
  weight_decay: 0.0
  adam_b1: 0.9
  adam_b2: 0.999
  adam_eps: 1.0e-08
  refresh_chunk: 4096
reward:
  from: docs/runs/quickstart9_h3neg_s16_freeze600k_cpu  # trained from runs/qs9_h3neg_s16_freeze600k, the same run
  seed: 0
  step: null
  init_policy: true
