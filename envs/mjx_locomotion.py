"""MuJoCo MJX Swimmer, Hopper and Walker2d with Gymnasium-v4 semantics (SPEC section 6).

Built directly on `mujoco.mjx` with the XML models that Gymnasium ships (its RK4 integrator and
timesteps included), so the physics is Gymnasium's; this module only re-states the v4 task
rules, each next to the line of `gymnasium/envs/mujoco/*_v4.py` it copies:

| task | frame skip | dt | reward | terminates when | observation | reset noise |
|---|---|---|---|---|---|---|
| swimmer | 4 | 0.04 | x velocity - 1e-4 |a|^2 | never | qpos[2:], qvel | U(+-0.1) |
| hopper | 4 | 0.008 | x velocity + 1 - 1e-3 |a|^2 | not healthy | qpos[1:], clip(qvel, +-10) | U(+-5e-3) |
| walker2d | 4 | 0.008 | x velocity + 1 - 1e-3 |a|^2 | not healthy | qpos[1:], clip(qvel, +-10) | U(+-5e-3) |

Hopper is healthy while qpos[2:] and qvel lie in (-100, 100), z = qpos[1] > 0.7 and the angle
qpos[2] lies in (-0.2, 0.2); Walker2d while 0.8 < z < 2 and -1 < angle < 1. Since v4 terminates
when unhealthy, the healthy reward is always paid. Episodes are truncated at 1000 steps (the
TimeLimit of the registered v4 tasks). One agent: per-agent arrays have a leading axis of 1. The
MJX data is `state.data`.

Solver settings are options (`env.solver_iterations`, `env.ls_iterations`): MJX's cost per step
grows with them (a vmapped batch iterates until its slowest environment converges). The default,
16 / 8 instead of the XML's 100 / 50, is measured (docs/RESULTS.md): the same parity with
Gymnasium on all three tasks to every digit, the same return of a trained Hopper policy, 17-19%
faster on the CPU. 4 / 2 breaks Walker2d's parity.

`env.rk4_stage_loop` (default on) steps with `rk4_step` below instead of `mujoco.mjx.step`: the
same RK4 integrator, but its four forward passes run in one loop, so the physics is traced and
compiled once per frame instead of four times (MJX unrolls three of them). It is the same
arithmetic in the same order, so it agrees with `mjx.step` to float32 rounding (XLA fuses the two
programs differently); a program of 20 vmapped Hopper steps compiled in 44 s instead of 107 s
(one slow CPU core, docs/RESULTS.md). It covers what these tasks have (hinge and slide joints, no actuator
activations); other models fall back to `mjx.step`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import base
from envs.schema import spec


@dataclasses.dataclass(frozen=True)
class Task:
    """The Gymnasium-v4 rules of one task (constructor defaults of its v4 class)."""
    xml: str
    frame_skip: int
    ctrl_cost_weight: float
    reset_noise_scale: float
    healthy_reward: float = 0.0
    position_dims_excluded: int = 1   # x (and y for the swimmer) left out of the observation
    clip_velocity: float = math.inf
    healthy_z: tuple[float, float] | None = None
    healthy_angle: tuple[float, float] | None = None
    healthy_state: tuple[float, float] | None = None  # bounds on qpos[2:] and qvel (hopper)


TASKS = {
    "swimmer": Task(xml="swimmer.xml", frame_skip=4, ctrl_cost_weight=1e-4, reset_noise_scale=0.1,
                    position_dims_excluded=2),
    "hopper": Task(xml="hopper.xml", frame_skip=4, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3,
                   healthy_reward=1.0, clip_velocity=10.0, healthy_z=(0.7, math.inf),
                   healthy_angle=(-0.2, 0.2), healthy_state=(-100.0, 100.0)),
    "walker2d": Task(xml="walker2d.xml", frame_skip=4, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3,
                     healthy_reward=1.0, clip_velocity=10.0, healthy_z=(0.8, 2.0), healthy_angle=(-1.0, 1.0)),
}


@dataclasses.dataclass(frozen=True)
class LocomotionParams:
    episode_length: int = spec(1000, low=1, doc="the v4 TimeLimit")
    solver_iterations: int = spec(16, low=1, doc="MJX constraint solver iterations (Gymnasium's XML: 100)")
    ls_iterations: int = spec(8, low=1, doc="MJX line-search iterations (Gymnasium's XML: 50)")
    reset_noise_scale: float | None = spec(None, low=0.0, doc="None: the task's v4 default")
    rk4_stage_loop: bool = spec(True, doc="RK4's four forward passes in one loop (physics compiles ~2.5x faster); "
                                          "false: mujoco.mjx.step")


@struct.dataclass
class LocomotionState:
    data: object      # mjx.Data
    t: jax.Array      # int32, steps since reset


def gymnasium_asset(xml: str) -> str:
    """Path of one of the XML models that Gymnasium ships (so the physics is Gymnasium's)."""
    try:
        import gymnasium
    except ImportError as error:  # pragma: no cover - the mjx extra installs it
        raise ImportError("the MuJoCo tasks load Gymnasium's XML models: pip install -e '.[mjx]'") from error
    return os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", xml)


def _mjx():
    """`mujoco.mjx`, imported without the lines it prints to stdout when the optional Warp
    backend is missing (they would break the JSON lines of the benchmarks)."""
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    return mjx


@functools.lru_cache(maxsize=None)
def _load(xml: str, solver_iterations: int, ls_iterations: int):
    """(CPU MjModel, MJX model) with the given solver settings; cached per setting."""
    import mujoco

    mjx = _mjx()
    model = mujoco.MjModel.from_xml_path(gymnasium_asset(xml))
    model.opt.iterations = solver_iterations
    model.opt.ls_iterations = ls_iterations
    with jax.ensure_compile_time_eval():  # concrete arrays even when first asked for inside a jit
        return model, mjx.put_model(model)


# Butcher tableau of MuJoCo's RK4 (mjx/_src/forward.py): stage i > 0 evaluates the state advanced by
# STAGE_A[i] * dt along stage i-1's derivatives, at time t + STAGE_A[i] * dt; the step advances
# along the STAGE_B-weighted sum. Stage 0 is the plain forward pass at the current state.
STAGE_A = np.array([0.0, 0.5, 0.5, 1.0])
STAGE_B = np.array([1.0, 2.0, 2.0, 1.0]) / 6.0


def supports_stage_loop(model) -> bool:
    """`rk4_step` integrates positions as qpos + dt * qvel and has no activations: hinge and
    slide joints only, na == 0, and the RK4 integrator."""
    import mujoco
    simple = {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}
    return (model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and model.na == 0
            and model.nq == model.nv and all(int(t) in simple for t in model.jnt_type))


def rk4_step(mx, d0):
    """One `mujoco.mjx.step` (RK4) with its four forward passes as one loop body: the same
    arithmetic in the same order (`mjx/_src/forward.py: rungekutta4, _advance`), for models that
    `supports_stage_loop`."""
    mjx = _mjx()
    dt = mx.opt.timestep

    def stage(carry, tableau):
        qvel_sum, qacc_sum, k_qvel, k_qacc, d = carry
        a, b = tableau
        # Stage 0 has a = 0 and k = 0: exactly the current state.
        d = d.replace(qpos=d0.qpos + dt * (a * k_qvel), qvel=d0.qvel + (a * k_qacc) * dt, time=d0.time + a * dt)
        d = mjx.forward(mx, d)
        return (qvel_sum + b * d.qvel, qacc_sum + b * d.qacc, d.qvel, d.qacc, d), None

    zero = jnp.zeros_like(d0.qvel)
    tableau = (jnp.asarray(STAGE_A, d0.qvel.dtype), jnp.asarray(STAGE_B, d0.qvel.dtype))
    (qvel_sum, qacc_sum, _, _, d), _ = jax.lax.scan(stage, (zero, zero, zero, zero, d0), tableau)
    return d.replace(qpos=d0.qpos + dt * qvel_sum, qvel=d0.qvel + qacc_sum * dt, time=d0.time + dt,
                     qacc_warmstart=d.qacc)


@dataclasses.dataclass(frozen=True)
class LocomotionEnv:
    """A Gymnasium-v4 MuJoCo task on MJX (hashable: the models are looked up, not stored)."""
    name: str
    params: LocomotionParams = LocomotionParams()

    @property
    def task(self) -> Task:
        return TASKS[self.name]

    @property
    def models(self):
        p = self.params
        return _load(self.task.xml, p.solver_iterations, p.ls_iterations)

    @property
    def num_agents(self) -> int:
        return 1

    @property
    def obs_dim(self) -> int:
        model = self.models[0]
        return model.nq - self.task.position_dims_excluded + model.nv

    @property
    def act_dim(self) -> int:
        return self.models[0].nu

    @property
    def action_low(self) -> float:
        return float(self.models[0].actuator_ctrlrange[:, 0].min())

    @property
    def action_high(self) -> float:
        return float(self.models[0].actuator_ctrlrange[:, 1].max())

    @property
    def episode_length(self) -> int:
        return self.params.episode_length

    @property
    def fixed_length(self) -> bool:
        return self.task.healthy_z is None  # Swimmer never terminates; Hopper and Walker2d fall

    @property
    def dt(self) -> float:
        return float(self.models[0].opt.timestep) * self.task.frame_skip

    @property
    def reset_noise_scale(self) -> float:
        s = self.params.reset_noise_scale
        return self.task.reset_noise_scale if s is None else s

    # -- dynamics
    def reset(self, key: jax.Array) -> tuple[LocomotionState, jax.Array]:
        """qpos0 and zero velocity plus uniform noise, as `reset_model` of the v4 tasks."""
        model = self.models[0]
        k_pos, k_vel = jax.random.split(key)
        s = self.reset_noise_scale
        qpos = jnp.asarray(model.qpos0, jnp.float32) + jax.random.uniform(k_pos, (model.nq,), minval=-s, maxval=s)
        qvel = jax.random.uniform(k_vel, (model.nv,), minval=-s, maxval=s)
        return self.state_from(qpos, qvel)

    def state_from(self, qpos: jax.Array, qvel: jax.Array) -> tuple[LocomotionState, jax.Array]:
        """The state with these joint positions and velocities (Gymnasium's `set_state`).

        Without `set_state`'s forward pass: the observation needs only qpos and qvel, and the next
        step starts with a forward pass that recomputes every derived quantity from them (the
        solver's warm start, `qacc_warmstart`, is not one of them), so the step is the same. It
        saves one of 17 forward passes per step where training resets every environment each
        step, and one physics copy in every compiled program. Body positions, contacts and the
        like in `state.data` are zeros until then: `mjx.forward(env.models[1], state.data)` fills
        them."""
        data = _mjx().make_data(self.models[1]).replace(qpos=qpos, qvel=qvel)
        state = LocomotionState(data=data, t=jnp.int32(0))
        return state, self.observe(state)

    def step(self, state: LocomotionState, action: jax.Array, key: jax.Array | None = None):
        """`frame_skip` MuJoCo steps with ctrl = action[0]; MuJoCo clamps ctrl to its range, the
        control cost uses the action as given (both as in Gymnasium)."""
        del key  # the physics is deterministic
        mjx = _mjx()
        task, mx = self.task, self.models[1]
        action = action[0]
        data = state.data.replace(ctrl=action)
        before = data.qpos[0]
        physics_step = mjx.step
        if self.params.rk4_stage_loop and supports_stage_loop(self.models[0]):
            physics_step = rk4_step
        data = jax.lax.fori_loop(0, task.frame_skip, lambda _, d: physics_step(mx, d), data)
        x_velocity = (data.qpos[0] - before) / self.dt
        healthy = self.is_healthy(data.qpos, data.qvel)
        reward = x_velocity + task.healthy_reward - task.ctrl_cost_weight * jnp.sum(action ** 2)
        new = LocomotionState(data=data, t=state.t + 1)
        terminated = jnp.logical_not(healthy) if task.healthy_z is not None else jnp.bool_(False)
        truncated = new.t >= self.params.episode_length
        info = {"x_velocity": x_velocity}
        return new, self.observe(new), reward[None], terminated[None], truncated[None], info

    def is_healthy(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        task = self.task
        if task.healthy_z is None:
            return jnp.bool_(True)
        z, angle = qpos[1], qpos[2]
        healthy = (task.healthy_z[0] < z) & (z < task.healthy_z[1])
        healthy &= (task.healthy_angle[0] < angle) & (angle < task.healthy_angle[1])
        if task.healthy_state is not None:
            state = jnp.concatenate([qpos[2:], qvel])
            healthy &= jnp.all((task.healthy_state[0] < state) & (state < task.healthy_state[1]))
        return healthy

    def observe(self, state: LocomotionState) -> jax.Array:
        """[1, obs_dim]: positions without the excluded x (and y), then (clipped) velocities."""
        task = self.task
        qpos = state.data.qpos[task.position_dims_excluded:]
        qvel = jnp.clip(state.data.qvel, -task.clip_velocity, task.clip_velocity)
        return jnp.concatenate([qpos, qvel])[None].astype(jnp.float32)


for _name in TASKS:
    base.register(_name, LocomotionParams, functools.partial(lambda name, params: LocomotionEnv(name, params), _name))
