# The paper's main experiment (SPEC 5 and 7): inverse MARL of the milling swarm. 25 fish,
# 50 zone-model demonstrations that mill (time-averaged rotation > 0.8), 5 M environment steps.
# The policy learns from replay rewards of the learned reward network; `episode_return` in the
# metrics stays the environment's own (rotation) reward, so it measures what the paper measures.
# If gcl.demos does not exist it is generated first (python -m imarl_jax.demos swarm ...).
env:
  name: swarm
  num_fish: 25
  episode_length: 1000
  reward: global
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
  demos: data/swarm_milling.npz
  demo_episodes: 50
  demo_min_rotation: 0.8
  reward_input: state        # as the reference
  reward_every: 10000        # SPEC 5 (reference: 5000); 1000 turned 4 of 4 seeds towards
                             # milling by 1 M steps, 10000 gave a school (RESULTS, session 11)
  demo_batch: 16
  background_batch: 16
  background_size: 512       # 20 episodes of 25 agent-trajectories
  pooling: full
  learning_rate: 1.0e-4
