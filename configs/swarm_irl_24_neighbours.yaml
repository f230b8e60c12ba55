# The swarm IRL of configs/swarm_irl.yaml with every other fish in the observation (24 nearest
# neighbours, 120 features) instead of SPEC's 7. Why: the zone model that makes the demonstrations
# mills only when each fish reacts to nearly all others; restricted to its 7 nearest neighbours it
# never mills, and a 7-neighbour clone of the demonstrations reaches rotation 0.2-0.3 (0.5-0.7 with
# all 24; benchmarks/swarm_bc.py, RESULTS session 12).
# Uses the settings that turned the 7-neighbour runs towards milling (reward_every 1000, tempered
# weights); the demonstrations (same episodes, wider observation) go to their own file.
env:
  name: swarm
  num_fish: 25
  episode_length: 1000
  reward: global
  num_neighbours: 24
train:
  total_steps: 5000000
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
  reward_width: 64
  reward_depth: 2
gcl:
  enabled: true
  demos: data/swarm_milling_24_neighbours.npz
  demo_episodes: 50
  demo_min_rotation: 0.8
  reward_input: state        # as the reference
  reward_every: 1000
  demo_batch: 16
  background_batch: 16
  background_size: 512       # 20 episodes of 25 agent-trajectories
  pooling: full
  learning_rate: 1.0e-4
  weight_temperature: 1000   # pools per-step geometric-mean densities (RESULTS, sessions 10-11)
