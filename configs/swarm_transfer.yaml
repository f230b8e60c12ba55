# Reward transfer (the paper's claim that the reward is the most transferable object, tested):
# a fresh policy trained from scratch on a frozen learned reward. Name the run that learned it:
#   python -m imarl_jax.train --config configs/swarm_transfer.yaml --set reward.from=runs/swarm_irl
#   python -m imarl_jax.train --config configs/swarm_transfer.yaml --set reward.from=runs/swarm_irl \
#       --set env.num_fish=50 --out runs/swarm_transfer_50
# The observation (7 nearest neighbours) has the same 35 dimensions at any number of fish.
env:
  name: swarm
  num_fish: 25
  episode_length: 1000
  reward: global             # only for the logged episode_return; training uses the learned reward
train:
  total_steps: 2000000
  num_envs: 1
  log_every: 50000
  checkpoint_every: 500000
replay:
  capacity: 262144
  start_size: 131072
vracer:
  gamma: 0.995
  batch_size: 128
  cutoff: 4.0
  learning_rate: 1.0e-4
reward:
  from: runs/swarm_irl       # the run that learned the reward (override with --set reward.from=...)
  seed: 0
