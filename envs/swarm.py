"""A vectorised 3-D fish-schooling swarm (zone model) as a multi-agent environment.

SPEC sections 1 and 2. The physical state (`SwarmState`: positions, headings, step) is kept apart
from the 35-dimensional observation, which `observe` derives from it, so analysis can perturb a
state and re-evaluate observations and rewards. The zone model itself is exposed as
`expert_action`, the (delta phi, delta theta) that turns each fish's heading the way the model
would; demonstrations are therefore made by the same `step` that RL uses.

Angles: polar angle theta = atan2(sqrt(x^2 + y^2), z) (= arccos z, but exact near the poles),
azimuth phi = atan2(y, x).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import base
from envs.schema import ConfigError, spec

_EPS = 1e-9


@dataclasses.dataclass(frozen=True)
class SwarmParams:
    num_fish: int = spec(25, low=2, doc="N")
    speed: float = spec(3.0, low=0.0, low_open=True)
    dt: float = spec(0.1, low=0.0, low_open=True)
    max_turn_deg: float = spec(4.0, low=0.0, high=180.0, low_open=True,
                               doc="expert turn limit and action bound, degrees")
    repulsion_radius: float = spec(0.6, low=0.0, doc="r_r")
    orientation_width: float = spec(2.0, low=0.0, doc="r_o = r_r + orientation_width")
    attraction_width: float = spec(15.0, low=0.0, doc="r_a = r_o + attraction_width")
    field_of_view: float = spec(4.49, low=0.0, high=2 * math.pi, doc="alpha, radians; blind cone behind")
    noise: str = spec("von_mises", choices=("von_mises", "normal", "none"),
                      doc="noise on the desired direction's two spherical angles")
    noise_kappa: float = spec(400.0, low=0.0, low_open=True, doc="von Mises concentration = 1/0.05^2")
    episode_length: int = spec(1000, low=1)
    num_neighbours: int = spec(7, low=1, doc="neighbours in the observation")
    reward: str = spec("global", choices=("global", "local"),
                       doc="forward-RL reward: R_t/T for all, or each fish's angular momentum along M")
    init_radius_factor: float = spec(0.1, low=0.0, low_open=True,
                                     doc="initial ball radius = N^(1/3) * factor * r_a")
    max_init_tries: int = spec(8, low=1, doc="candidate initial states drawn at once; the first in which every fish "
                               "perceives another is used (25 fish: 99.9% of draws qualify)")

    def validate(self, prefix: str) -> None:
        if self.num_neighbours > self.num_fish - 1:
            raise ConfigError(f"{prefix}.num_neighbours: {self.num_neighbours} is out of range; "
                              f"must be <= num_fish - 1 = {self.num_fish - 1}")


@struct.dataclass
class Zone:
    """Zone-model parameters as arrays, so CMA-ES can vmap over candidate radii."""
    repulsion: jax.Array
    orientation: jax.Array
    attraction: jax.Array
    field_of_view: jax.Array

    @classmethod
    def from_params(cls, params: SwarmParams) -> "Zone":
        r_o = params.repulsion_radius + params.orientation_width
        return cls(repulsion=jnp.float32(params.repulsion_radius), orientation=jnp.float32(r_o),
                   attraction=jnp.float32(r_o + params.attraction_width),
                   field_of_view=jnp.float32(params.field_of_view))


@struct.dataclass
class SwarmState:
    positions: jax.Array  # [N, 3]
    headings: jax.Array   # [N, 3], unit vectors
    t: jax.Array          # int32 step count within the episode


# ----------------------------------------------------------------------------- geometry

def normalise(v: jax.Array) -> jax.Array:
    """Unit vector along the last axis; a zero vector stays zero."""
    norm = jnp.linalg.norm(v, axis=-1, keepdims=True)
    return v / jnp.maximum(norm, _EPS)


def atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """`jnp.arctan2` as plain arithmetic (Cephes' atanf polynomial after reduction to [0, tan(pi/8)]),
    signed zeros and the branch cut as NumPy's. XLA:CPU calls libm's scalar atan2 element by
    element; this vectorises, 10 times faster, and is about as accurate (max error 2.7e-7 rad
    against float64 over 1e6 draws; jnp.arctan2: 2.4e-7). The observation spends most of its time
    in atan2."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    t = lo / jnp.where(hi > 0, hi, 1)                       # in [0, 1]
    reduce = t > 0.41421356237309503                         # tan(pi / 8): use atan t = pi/4 + atan((t-1)/(t+1))
    u = jnp.where(reduce, (t - 1) / (t + 1), t)
    z = u * u
    a = (((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1) * z * u + u
    a = jnp.where(reduce, np.float32(np.pi / 4) + a, a)
    a = jnp.where(ay > ax, np.float32(np.pi / 2) - a, a)
    a = jnp.where(jnp.signbit(x), np.float32(np.pi) - a, a)
    return jnp.where(jnp.signbit(y), -a, a)


def polar_angle(v: jax.Array) -> jax.Array:
    return atan2(jnp.linalg.norm(v[..., :2], axis=-1), v[..., 2])


def azimuth(v: jax.Array) -> jax.Array:
    return atan2(v[..., 1], v[..., 0])


def wrap_angle(x: jax.Array) -> jax.Array:
    """Wrap to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - x, 2 * jnp.pi)


def from_spherical(theta: jax.Array, phi: jax.Array) -> jax.Array:
    """Unit vector from polar and azimuth angles. A theta outside [0, pi] is reflected through the
    pole by the formula itself (sin theta changes sign), so no heading flips or becomes NaN."""
    sin_t = jnp.sin(theta)
    v = jnp.stack([sin_t * jnp.cos(phi), sin_t * jnp.sin(phi), jnp.cos(theta)], axis=-1)
    return normalise(v)


def angle_between(u: jax.Array, v: jax.Array) -> jax.Array:
    """True angle between vectors, accurate for small angles (atan2 of |u x v| and u . v)."""
    return atan2(jnp.linalg.norm(jnp.cross(u, v), axis=-1), jnp.sum(u * v, axis=-1))


def apply_action(headings: jax.Array, action: jax.Array) -> jax.Array:
    """Add (delta phi, delta theta) to each heading's spherical angles and convert back."""
    theta = polar_angle(headings) + action[..., 1]
    phi = azimuth(headings) + action[..., 0]
    return from_spherical(theta, phi)


def heading_change_to_action(old: jax.Array, new: jax.Array) -> jax.Array:
    """The (delta phi, delta theta) that `apply_action` needs to turn `old` into `new`."""
    d_phi = wrap_angle(azimuth(new) - azimuth(old))
    d_theta = polar_angle(new) - polar_angle(old)
    return jnp.stack([d_phi, d_theta], axis=-1)


def rotation(positions: jax.Array, headings: jax.Array) -> jax.Array:
    """Milling order parameter R in [0, 1] over the agent axis (-2); any leading batch axes."""
    centred = positions - jnp.mean(positions, axis=-2, keepdims=True)
    momentum = jnp.cross(normalise(centred), headings)
    return jnp.linalg.norm(jnp.sum(momentum, axis=-2), axis=-1) / positions.shape[-2]


def polarization(headings: jax.Array) -> jax.Array:
    """Schooling order parameter P in [0, 1] over the agent axis (-2)."""
    return jnp.linalg.norm(jnp.sum(headings, axis=-2), axis=-1) / headings.shape[-2]


def school_radius(positions: jax.Array) -> jax.Array:
    """Mean distance of the agents (axis -2) from their centroid; any leading batch axes. With
    `nearest_distance`, tells a tight mill from a wide one of the same rotation."""
    centred = positions - jnp.mean(positions, axis=-2, keepdims=True)
    return jnp.mean(jnp.linalg.norm(centred, axis=-1), axis=-1)


def nearest_distance(positions: jax.Array) -> jax.Array:
    """Mean over the agents (axis -2) of the distance to the nearest other agent."""
    diff = positions[..., None, :, :] - positions[..., :, None, :]
    squared = jnp.where(jnp.eye(positions.shape[-2], dtype=bool), jnp.inf, jnp.sum(diff * diff, axis=-1))
    return jnp.mean(jnp.sqrt(jnp.min(squared, axis=-1)), axis=-1)  # N square roots, not N^2


def order_parameters(positions: jax.Array, headings: jax.Array) -> dict:
    """The per-step swarm metrics that training logs and evaluation averages over episodes."""
    return {"rotation": rotation(positions, headings), "polarization": polarization(headings),
            "school_radius": school_radius(positions), "nearest_distance": nearest_distance(positions)}


ORDER_PARAMETERS = ("rotation", "polarization", "school_radius", "nearest_distance")


def _pairwise(positions: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Displacements x_j - x_i [N, N, 3], distances [N, N] and unit vectors e_ij [N, N, 3]."""
    diff = positions[None, :, :] - positions[:, None, :]
    dist = jnp.sqrt(jnp.sum(diff * diff, axis=-1) + 1e-30)
    eye = jnp.eye(positions.shape[0], dtype=bool)
    dist = jnp.where(eye, 0.0, dist)
    unit = diff / jnp.maximum(dist, _EPS)[..., None]
    return diff, dist, unit


# ----------------------------------------------------------------------------- zone model

def _perception(positions: jax.Array, headings: jax.Array, zone: Zone):
    _, dist, unit = _pairwise(positions)
    not_self = ~jnp.eye(positions.shape[0], dtype=bool)
    cos_half_fov = jnp.cos(zone.field_of_view / 2)
    visible = (jnp.einsum("ik,ijk->ij", headings, unit) >= cos_half_fov) & not_self
    repel = (dist < zone.repulsion) & not_self
    orient = visible & (dist >= zone.repulsion) & (dist < zone.orientation)
    attract = visible & (dist >= zone.orientation) & (dist <= zone.attraction)
    return unit, repel, orient, attract


def desired_direction(positions: jax.Array, headings: jax.Array, zone: Zone,
                      mask: jax.Array | None = None) -> jax.Array:
    """Zone-model desired direction before noise (SPEC section 1, steps 1 to 3). `mask` [N, N]
    (i perceives j) restricts whom each fish reacts to, e.g. to its k nearest (analysis only)."""
    unit, repel, orient, attract = _perception(positions, headings, zone)
    if mask is not None:
        repel, orient, attract = repel & mask, orient & mask, attract & mask
    d_repel = -jnp.einsum("ij,ijk->ik", repel.astype(unit.dtype), unit)
    o = normalise(jnp.einsum("ij,jk->ik", orient.astype(unit.dtype), headings))
    a = normalise(jnp.einsum("ij,ijk->ik", attract.astype(unit.dtype), unit))
    has_o = jnp.any(orient, axis=1, keepdims=True)
    has_a = jnp.any(attract, axis=1, keepdims=True)
    social = jnp.where(has_o & has_a, 0.5 * (o + a), jnp.where(has_o, o, jnp.where(has_a, a, headings)))
    d = jnp.where(jnp.any(repel, axis=1, keepdims=True), normalise(d_repel), social)
    degenerate = jnp.linalg.norm(d, axis=-1, keepdims=True) < 1e-6
    return normalise(jnp.where(degenerate, headings, d))


def perceives_someone(positions: jax.Array, headings: jax.Array, zone: Zone) -> jax.Array:
    """[N] bool: fish i has a neighbour in its repulsion zone or visible within r_a."""
    _, repel, orient, attract = _perception(positions, headings, zone)
    return jnp.any(repel | orient | attract, axis=1)


VON_MISES_PROPOSALS = 24


def sample_von_mises(key: jax.Array, kappa: float, shape: tuple) -> jax.Array:
    """Von Mises(0, kappa) by Best & Fisher (1979) rejection with a fixed number of proposals.

    Each sample draws `VON_MISES_PROPOSALS` proposals at once and keeps the first accepted one.
    No while loop: on a GPU every trip of a while loop copies its predicate to the host and drains
    the launch queue. Acceptance is at least 0.658 per proposal (kappa = 400: 0.658), so all 24
    fail with probability < 0.342^24 = 7e-12; that sample falls back to the normal approximation
    N(0, 1/kappa)."""
    tau = 1.0 + math.sqrt(1.0 + 4.0 * kappa * kappa)
    rho = (tau - math.sqrt(2.0 * tau)) / (2.0 * kappa)
    r = (1.0 + rho * rho) / (2.0 * rho)
    k_u, k_fallback = jax.random.split(key)
    u1, u2, u3 = jax.random.uniform(k_u, (3, VON_MISES_PROPOSALS) + shape, minval=1e-12, maxval=1.0)
    z = jnp.cos(jnp.pi * u1)
    f = (1.0 + r * z) / (r + z)
    c = kappa * (r - f)
    accept = (c * (2.0 - c) - u2 > 0) | (jnp.log(c / u2) + 1.0 - c >= 0)
    proposals = jnp.sign(u3 - 0.5) * jnp.arccos(jnp.clip(f, -1.0, 1.0))
    first = jnp.argmax(accept, axis=0)
    sample = jnp.take_along_axis(proposals, first[None], axis=0)[0]
    fallback = jax.random.normal(k_fallback, shape) / math.sqrt(kappa)
    return jnp.where(jnp.any(accept, axis=0), sample, fallback)


def turn_towards(headings: jax.Array, desired: jax.Array, max_turn: float) -> jax.Array:
    """Rotate each heading towards `desired` by at most `max_turn` radians in their common plane."""
    cos_angle = jnp.sum(headings * desired, axis=-1, keepdims=True)
    within = angle_between(headings, desired)[..., None] <= max_turn
    perpendicular = desired - cos_angle * headings
    # Antiparallel: every plane through the heading is a shortest turn; pick one deterministically.
    fallback = jnp.cross(headings, jnp.array([0.0, 0.0, 1.0]))
    fallback = jnp.where(jnp.linalg.norm(fallback, axis=-1, keepdims=True) < 1e-3,
                         jnp.cross(headings, jnp.array([1.0, 0.0, 0.0])), fallback)
    small = jnp.linalg.norm(perpendicular, axis=-1, keepdims=True) < 1e-6
    perpendicular = normalise(jnp.where(small, fallback, perpendicular))
    turned = jnp.cos(max_turn) * headings + jnp.sin(max_turn) * perpendicular
    return normalise(jnp.where(within, desired, turned))


def _neighbour_ranks(positions: jax.Array):
    """Displacements x_j - x_i per coordinate [N, N] and the rank of j among i's neighbours
    (0: nearest; ties by index; self last)."""
    n = positions.shape[0]
    x, y, z = positions[:, 0], positions[:, 1], positions[:, 2]
    dx, dy, dz = x[None, :] - x[:, None], y[None, :] - y[:, None], z[None, :] - z[:, None]
    d2 = jnp.where(jnp.eye(n, dtype=bool), jnp.inf, dx * dx + dy * dy + dz * dz)
    order = jnp.arange(n)
    nearer = (d2[:, None, :] < d2[:, :, None]) | ((d2[:, None, :] == d2[:, :, None]) & (order[None, None, :] < order[None, :, None]))
    return dx, dy, dz, jnp.sum(nearer, axis=-1)


def nearest_mask(positions: jax.Array, k: int) -> jax.Array:
    """[N, N] bool: j is one of the k nearest neighbours of i (the observation's neighbours)."""
    return _neighbour_ranks(positions)[3] < k


def nearest_neighbour_features(positions: jax.Array, headings: jax.Array, k: int,
                               attraction_radius: jax.Array) -> jax.Array:
    """The swarm observation [N, 5 k], feature-major (SPEC section 2).

    Written coordinate-wise and sort-free: the rank of j among i's neighbours is the number of
    nearer fish, and a one-hot contraction gathers the k nearest. On a CPU this runs several
    times faster than `lax.top_k` plus gathers on [N, N, 3] arrays, and it is tiny on a GPU.
    """
    n = positions.shape[0]
    dx, dy, dz, rank = _neighbour_ranks(positions)
    order = jnp.arange(n)
    pick = rank[:, :, None] == jnp.arange(k)                             # [N, N(j), k] one-hot
    idx = jnp.sum(jnp.where(pick, order[None, :, None], 0), axis=1)      # [N, k] neighbour index
    gather = lambda v: jnp.take_along_axis(v, idx, axis=1)  # noqa: E731
    sx, sy, sz = gather(dx), gather(dy), gather(dz)                      # [N, k] displacements
    theta, phi = polar_angle(headings), azimuth(headings)                # [N]
    theta_j, phi_j = theta[idx], phi[idx]
    horizontal = jnp.sqrt(sx * sx + sy * sy)
    d = jnp.sqrt(horizontal * horizontal + sz * sz)
    width = 0.33 * attraction_radius
    kernel = jnp.exp(-0.5 * (d / width) ** 2) / jnp.sqrt(2 * jnp.pi * width ** 2)
    bearing_azimuth = wrap_angle(atan2(sy, sx) - phi[:, None])
    bearing_polar = atan2(horizontal, sz) - theta[:, None]
    heading_azimuth = wrap_angle(phi_j - phi[:, None])
    heading_polar = theta_j - theta[:, None]
    features = [kernel, bearing_azimuth, bearing_polar, heading_azimuth, heading_polar]
    return jnp.concatenate(features, axis=-1).astype(jnp.float32)


# ----------------------------------------------------------------------------- environment

@dataclasses.dataclass(frozen=True)
class SwarmEnv:
    params: SwarmParams = SwarmParams()
    name: str = "swarm"

    # Static sizes and bounds of the interface.
    @property
    def num_agents(self) -> int:
        return self.params.num_fish

    @property
    def obs_dim(self) -> int:
        return self.neighbour_features * self.params.num_neighbours

    @property
    def neighbour_features(self) -> int:
        """Features per neighbour in the feature-major observation (networks.NeighbourEncoder)."""
        return 5

    @property
    def act_dim(self) -> int:
        return 2

    @property
    def action_low(self) -> float:
        return -math.radians(self.params.max_turn_deg)

    @property
    def action_high(self) -> float:
        return math.radians(self.params.max_turn_deg)

    @property
    def episode_length(self) -> int:
        return self.params.episode_length

    @property
    def fixed_length(self) -> bool:
        return True  # nothing terminates a school

    @property
    def info_keys(self) -> tuple[str, ...]:
        """The per-step metrics of `step`'s info (training logs their episode averages)."""
        return ORDER_PARAMETERS

    @property
    def zone(self) -> Zone:
        return Zone.from_params(self.params)

    @property
    def init_radius(self) -> float:
        p = self.params
        r_a = p.repulsion_radius + p.orientation_width + p.attraction_width
        return p.num_fish ** (1.0 / 3.0) * p.init_radius_factor * r_a

    # -- dynamics
    def reset(self, key: jax.Array) -> tuple[SwarmState, jax.Array]:
        n = self.params.num_fish
        zone = self.zone

        def sample(k):
            k_dir, k_rad, k_head = jax.random.split(k, 3)
            direction = normalise(jax.random.normal(k_dir, (n, 3)))
            radius = self.init_radius * jax.random.uniform(k_rad, (n, 1)) ** (1.0 / 3.0)
            headings = normalise(jax.random.normal(k_head, (n, 3)))
            return direction * radius, headings

        # All candidates at once rather than a resampling while loop (no host round trip per trip
        # on a GPU); the first valid candidate is used, the last one if none is.
        positions, headings = jax.vmap(sample)(jax.random.split(key, self.params.max_init_tries))
        valid = jax.vmap(lambda p, h: jnp.all(perceives_someone(p, h, zone)))(positions, headings)
        pick = jnp.where(jnp.any(valid), jnp.argmax(valid), self.params.max_init_tries - 1)
        positions, headings = positions[pick], headings[pick]
        state = SwarmState(positions=positions, headings=headings, t=jnp.int32(0))
        return state, self.observe(state)

    def step(self, state: SwarmState, action: jax.Array, key: jax.Array | None = None):
        """Apply each fish's (delta phi, delta theta), clipped to the action box, then move."""
        del key  # the dynamics are deterministic given the action
        return self.transition(state, jnp.clip(action, self.action_low, self.action_high))

    def transition(self, state: SwarmState, action: jax.Array):
        """`step` without the action box: the zone model's own turns can exceed +-4 degrees in
        delta phi near the poles, where a 4-degree true turn needs a larger azimuth change."""
        headings = apply_action(state.headings, action)
        positions = state.positions + self.params.speed * self.params.dt * headings
        new = SwarmState(positions=positions, headings=headings, t=state.t + 1)
        reward = self.reward(new)
        n = self.params.num_fish
        terminated = jnp.zeros((n,), dtype=bool)
        truncated = jnp.broadcast_to(new.t >= self.params.episode_length, (n,))
        return new, self.observe(new), reward, terminated, truncated, order_parameters(positions, headings)

    def reward(self, state: SwarmState) -> jax.Array:
        """Forward-RL reward [N] of a state (only used when the reward is known)."""
        n = self.params.num_fish
        if self.params.reward == "global":
            value = rotation(state.positions, state.headings) / self.params.episode_length
            return jnp.broadcast_to(value, (n,))
        centred = normalise(state.positions - jnp.mean(state.positions, axis=0))
        momentum = jnp.cross(centred, state.headings)
        return momentum @ normalise(jnp.sum(momentum, axis=0))

    def observe(self, state: SwarmState) -> jax.Array:
        """[N, 5 K] features of the K nearest neighbours, feature-major (SPEC section 2)."""
        return nearest_neighbour_features(state.positions, state.headings, self.params.num_neighbours,
                                          self.zone.attraction)

    # -- the expert
    def expert_heading(self, state: SwarmState, key: jax.Array, zone: Zone | None = None,
                       mask: jax.Array | None = None) -> jax.Array:
        """The zone model's next headings (noise included, turn limited), before any action box;
        `mask` as in `desired_direction`."""
        zone = self.zone if zone is None else zone
        desired = desired_direction(state.positions, state.headings, zone, mask)
        if self.params.noise != "none":
            n = self.params.num_fish
            if self.params.noise == "von_mises":
                noise = sample_von_mises(key, self.params.noise_kappa, (n, 2))
            else:
                noise = jax.random.normal(key, (n, 2)) / math.sqrt(self.params.noise_kappa)
            desired = from_spherical(polar_angle(desired) + noise[:, 0], azimuth(desired) + noise[:, 1])
        return turn_towards(state.headings, desired, math.radians(self.params.max_turn_deg))

    def expert_action(self, state: SwarmState, key: jax.Array, zone: Zone | None = None,
                      mask: jax.Array | None = None) -> jax.Array:
        """[N, 2] (delta phi, delta theta) that turns each heading into the zone model's next one.

        Not clipped: `transition` with it is the zone model itself; `step` (which clips) with it
        reproduces the expert's next heading wherever the action lies inside the box."""
        new = self.expert_heading(state, key, zone, mask)
        return heading_change_to_action(state.headings, new)

    def expert_step(self, state: SwarmState, key: jax.Array, zone: Zone | None = None,
                    mask: jax.Array | None = None):
        """One zone-model step: returns (action, transition outputs...)."""
        action = self.expert_action(state, key, zone, mask)
        return (action,) + self.transition(state, action)


def rollout_expert(env: SwarmEnv, key: jax.Array, zone: Zone | None = None, record: bool = True,
                   nearest: int | None = None):
    """Simulate one zone-model episode; returns a dict of per-step arrays ([T, N, ...] and [T]).

    With `record=False` only rotation and polarization come back (cheap, for CMA-ES). With
    `nearest` each fish reacts only to its `nearest` nearest neighbours (those the observation
    shows), not to every fish it perceives: an analysis variant, not the demonstrator.
    """
    k_reset, k_run = jax.random.split(key)
    state, obs = env.reset(k_reset)

    def one_step(carry, k):
        state, obs = carry
        mask = None if nearest is None else nearest_mask(state.positions, nearest)
        action, new, new_obs, reward, _, _, _ = env.expert_step(state, k, zone, mask)
        # Everything recorded at index t describes the state s_t that obs[t] observes.
        out = {"rotation": rotation(state.positions, state.headings),
               "polarization": polarization(state.headings)}
        if record:
            # The policy lives in the action box, so demonstrations record the box projection;
            # `clipped` counts where that differs from the zone model's own turn (near the poles).
            clipped = jnp.clip(action, env.action_low, env.action_high)
            out.update(obs=obs, actions=clipped, clipped=jnp.any(clipped != action, axis=-1), rewards=reward,
                       positions=state.positions, headings=state.headings)
        return (new, new_obs), out

    keys = jax.random.split(k_run, env.episode_length)
    _, traj = jax.lax.scan(one_step, (state, obs), keys)
    return traj


def rollout_random(env: SwarmEnv, key: jax.Array):
    """One episode of every fish turning uniformly at random inside the action box each step: what
    an untrained policy does, so a counter-example for GCL's partition function (`gcl.negatives`)
    where a reward learned from schools alone is flat. Same per-step dict as `rollout_expert`."""
    k_reset, k_run = jax.random.split(key)
    state, obs = env.reset(k_reset)
    shape = (env.params.num_fish, env.act_dim)

    def one_step(carry, k):
        state, obs = carry
        action = jax.random.uniform(k, shape, minval=env.action_low, maxval=env.action_high)
        new, new_obs, reward, _, _, _ = env.step(state, action)
        out = {"rotation": rotation(state.positions, state.headings),
               "polarization": polarization(state.headings), "obs": obs, "actions": action,
               "rewards": reward, "positions": state.positions, "headings": state.headings}
        return (new, new_obs), out

    _, traj = jax.lax.scan(one_step, (state, obs), jax.random.split(k_run, env.episode_length))
    return traj


base.register("swarm", SwarmParams, lambda params: SwarmEnv(params=params))
