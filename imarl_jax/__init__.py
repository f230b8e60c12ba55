"""imarl-jax: inverse multi-agent reinforcement learning (ReF-ER V-RACER + guided cost learning) in JAX."""

__version__ = "0.1.0"
