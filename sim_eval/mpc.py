"""Sampling-based model-predictive control (MPPI over spline offsets) with batched MuJoCo rollouts.

The planner of :mod:`sim_eval.tracking`, in the style of MuJoCo MPC's sampling
planners (Howell et al., "Predictive Sampling", arXiv 2212.00541) with MPPI's
averaging update (Williams et al., "Information Theoretic MPC", ICRA 2017):

1. the plan is ``num_knots`` knots of an offset ``u`` (one value per actuator),
   spread evenly over the horizon and interpolated linearly in time;
2. ``num_samples - 1`` noisy copies of the plan (Gaussian noise, ``noise`` per
   actuator) plus the plan itself are rolled out from the plant's state;
3. the new plan is the average of the samples weighted by
   ``exp(-(c - c_min) / (temperature * std(c)))``;
4. the plant runs the plan's first ``1 / replan_hz`` seconds, the plan is
   shifted to the new time and multiplied by ``decay`` (its warm start).

Batched rollouts: every rollout goes through :class:`BatchRollout`, a function
of ``(N, nstate)`` initial states and ``(N, H, nu)`` controls that returns
``(N, H, nstate)`` states and ``(N, H, nsensordata)`` sensor values. Here it is
``mujoco.rollout`` on a thread pool (CPU). On a GPU, the same call is one
batched scan in MJX or MuJoCo Warp; a drop-in replacement, written for MJX::

    import jax, mujoco
    from mujoco import mjx

    mx = mjx.put_model(model)          # the same MjModel (timestep, solver, contacts)

    def _one(state, controls):         # state: (nstate,) FULLPHYSICS; controls: (H, nu)
        d = mjx.make_data(mx).replace(qpos=state[1:1 + model.nq], qvel=state[1 + model.nq:])
        def step(d, u):
            d = mjx.step(mx, d.replace(ctrl=u))
            return d, (jax.numpy.concatenate([d.time[None], d.qpos, d.qvel]), d.sensordata)
        return jax.lax.scan(step, d, controls)[1]

    batched = jax.jit(jax.vmap(_one))  # (N, nstate), (N, H, nu) -> ((N, H, nstate), (N, H, ns))

Pass any callable with that signature as ``rollout=`` to
:func:`sim_eval.tracking.track_motion`. Keep the planner's timestep equal to
the plant's: planning at 1/240 s for a 1/480 s plant drifts off the reference
within half a second.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from mujoco import rollout as _rollout

from avatarposer.errors import AvatarPoserError
from avatarposer.geometry.splines import interpolate_linear

from avatarposer.config import check_numbers

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS  # time, qpos, qvel, act, plugin state


@dataclasses.dataclass(frozen=True)
class MPPIConfig:
    """Settings of the MPPI planner.

    Attributes:
        num_samples: rollouts per replan, the current plan included.
        horizon: planning horizon [s].
        num_knots: spline knots over the horizon (linear interpolation).
        noise: standard deviation of the knot noise [rad], times the per-actuator scale.
        temperature: MPPI temperature in units of the sample costs' standard deviation.
        decay: factor on the warm-started plan at each replan (keeps offsets from creeping); 0.95 at
            60 Hz is the 0.9 per 1/30 s of the first tracker.
        replan_hz: replanning rate [Hz]; the plant runs the plan for ``1 / replan_hz`` s in between
            (60: every frame of :mod:`sim_eval.tracking`; docs/tracking.md: 30 Hz with 48 rollouts fell
            where 60 Hz with 32 tracked).
        iterations: planner iterations per replan.
    """

    num_samples: int = 32
    horizon: float = 0.5
    num_knots: int = 4
    noise: float = 0.05
    temperature: float = 0.1
    decay: float = 0.95
    replan_hz: float = 60.0
    iterations: int = 1

    def __post_init__(self):
        check_numbers(self, strict=True)
        if self.num_samples < 2 or self.num_knots < 2:
            raise AvatarPoserError(f"MPPIConfig needs num_samples >= 2 and num_knots >= 2, got {self.num_samples} "
                                   f"and {self.num_knots}")
        if self.decay > 1:
            raise AvatarPoserError(f"MPPIConfig.decay must be in (0, 1], got {self.decay}")


class BatchRollout:
    """``(N, nstate)`` initial states and ``(N, H, nu)`` controls -> states and sensor values (CPU threads).

    Wraps ``mujoco.rollout.Rollout`` with ``nthread`` threads (0: the calling
    thread) and one ``MjData`` per thread. States are ``STATE_SPEC`` vectors
    (``mj_getState``). Returns ``(states (N, H, nstate), sensordata (N, H, nsensordata))``:
    ``states[:, j]`` is the state after step ``j + 1``, ``sensordata[:, j]`` the
    sensors of the state before step ``j + 1`` (MuJoCo evaluates them in ``mj_forward``).
    Use as a context manager or call :meth:`close`.
    """

    def __init__(self, model: mujoco.MjModel, nthread: int = 0, control_spec: int = mujoco.mjtState.mjSTATE_CTRL):
        self.model = model
        self.nthread = int(nthread)
        self.control_spec = int(control_spec)
        self._datas = [mujoco.MjData(model) for _ in range(max(1, self.nthread))]
        self._pool = _rollout.Rollout(nthread=self.nthread)

    def __enter__(self) -> "BatchRollout":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __call__(self, initial_state: np.ndarray, controls: np.ndarray,
                 initial_warmstart: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        if self._pool is None:
            raise RuntimeError("BatchRollout is closed")
        n, h = controls.shape[:2]
        chunk = max(1, n // max(1, self.nthread))
        return self._pool.rollout(self.model, self._datas, initial_state, controls, control_spec=self.control_spec,
                                  initial_warmstart=initial_warmstart, chunk_size=chunk)


def knot_times(config: MPPIConfig) -> np.ndarray:
    """(num_knots,) knot times [s] from the plan's start, evenly over the horizon."""
    return np.linspace(0.0, config.horizon, config.num_knots)


def interpolate_knots(knots: np.ndarray, times: np.ndarray, at: np.ndarray) -> np.ndarray:
    """(..., len(at), nu) linear interpolation of (..., K, nu) ``knots`` at ``times`` (K,), held beyond the ends."""
    return interpolate_linear(times, knots, at, axis=-2)


def mppi_weights(costs: np.ndarray, temperature: float) -> np.ndarray:
    """(N,) normalized MPPI weights ``exp(-(c - c_min) / (temperature * std c))`` of (N,) ``costs``."""
    costs = np.where(np.isfinite(costs), costs, np.inf)
    finite = costs[np.isfinite(costs)]
    if finite.size == 0:
        return np.full(len(costs), 1.0 / len(costs))
    scale = temperature * max(float(finite.std()), 1e-12)
    w = np.exp(-(costs - finite.min()) / scale)
    return w / w.sum()


class MPPIPlanner:
    """MPPI over linear-spline offsets (module docstring); the cost is a function of the rollouts.

    Args:
        config: planner settings.
        nu: number of actuators.
        noise_scale: (nu,) per-actuator factor on ``config.noise``.
        rng: random generator (the seed of a run).
    """

    def __init__(self, config: MPPIConfig, nu: int, noise_scale: np.ndarray, rng: np.random.Generator):
        self.config = config
        self.times = knot_times(config)
        self.sigma = config.noise * np.asarray(noise_scale, dtype=float)
        if self.sigma.shape != (nu,):
            raise AvatarPoserError(f"noise_scale must have shape ({nu},), got {np.shape(noise_scale)}")
        self.knots = np.zeros((config.num_knots, nu))
        self.rng = rng

    def shift(self, dt: float) -> None:
        """Move the plan's start ``dt`` seconds later (warm start) and multiply it by ``config.decay``."""
        self.knots = self.config.decay * interpolate_knots(self.knots, self.times, self.times + dt)

    def samples(self) -> np.ndarray:
        """(N, K, nu) candidate knots: the plan itself first, then noisy copies."""
        n = self.config.num_samples
        noise = self.rng.standard_normal((n - 1,) + self.knots.shape) * self.sigma
        return np.concatenate([self.knots[None], self.knots[None] + noise])

    def update(self, samples: np.ndarray, costs: np.ndarray) -> np.ndarray:
        """Set the plan to the MPPI average of ``samples`` (N, K, nu) with ``costs`` (N,); returns the weights."""
        w = mppi_weights(costs, self.config.temperature)
        self.knots = np.tensordot(w, samples, axes=1)
        return w

    def offsets(self, at: np.ndarray) -> np.ndarray:
        """(len(at), nu) the plan's offsets at times ``at`` [s] from its start."""
        return interpolate_knots(self.knots, self.times, at)
