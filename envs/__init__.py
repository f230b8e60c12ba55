"""Pure, jit/vmap-able environments. `envs.make(name, **options)` builds one by name."""

from envs.base import Environment, default_params, make, make_from_params, params_class, register, registered
from envs.schema import ConfigError

__all__ = ["ConfigError", "Environment", "default_params", "make", "make_from_params",
           "params_class", "register", "registered"]
