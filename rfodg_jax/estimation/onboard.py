"""The estimator on the simulation clock: which sensor samples reach the filter in a physics step.

The filter sees what a flight controller sees: each sensor's held sample (NaN while dropped) once
it exists. A sample stamped exactly at a step's start is held in that step; one stamped inside a
step is held from the next (:mod:`rfodg_jax.sensors.suite`). GNSS fixes arrive ``gps_delay_s``
later still, rounded to whole physics steps. Every "does a sample arrive in this step" question
depends only on the step index, so under vmap the updates stay real branches (``lax.cond``): a
5 Hz GNSS update costs 5 updates a second, not 200. The prediction of an IMU at the physics rate
runs in every step, so it is no branch (on a GPU each branch waits for its predicate on the host).

Per step, after the sensors have sampled it: the updates of whatever arrived (GNSS, barometer,
LiDAR) at the filter's current time, then the prediction with the IMU sample of this step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rfodg_jax.estimation import ekf
from rfodg_jax.sensors.schedule import Clock


def held_in_step(clock: Clock, step_index):
    """(whether a sample becomes held during physics step ``step_index``, its index k)."""
    i = jnp.asarray(step_index, jnp.int32)
    has_n, k_n, a_n = clock.sample_in_step(i)
    has_p, k_p, a_p = clock.sample_in_step(i - 1)
    now = has_n & (a_n == 0.0) & (i >= 0)
    prev = has_p & (a_p > 0.0) & (i >= 1)
    return now | prev, jnp.where(now, k_n, k_p)


def delay_steps(cfg: ekf.EstimatorConfig, physics_rate_hz: float) -> int:
    return int(round(cfg.gps_delay_s * physics_rate_hz))


def step(cfg: ekf.EstimatorConfig, sensors_cfg, physics_rate_hz: float, hf, est: ekf.EkfState, channels, step_index):
    """The filter after physics step ``step_index``, given the sensor channels after it."""
    names = ("imu", "gps", "baro", "lidar")
    clocks = dict(zip(names, sensors_cfg.clocks))

    def arrived(name, delay=0):
        has, k = held_in_step(clocks[name], step_index - delay)
        ch = channels[name]
        valid = (ch.held_k == k) & jnp.all(jnp.isfinite(ch.held))
        return has, k, ch.held, valid

    if cfg.use_gps:
        has, k, z, valid = arrived("gps", delay_steps(cfg, physics_rate_hz))
        stamp = k.astype(jnp.float32) / clocks["gps"].rate_hz
        est = jax.lax.cond(has, lambda e: ekf.fuse_gps(cfg, e, z, stamp, valid)[0], lambda e: e, est)
    if cfg.use_baro:
        has, _, z, valid = arrived("baro")
        est = jax.lax.cond(has, lambda e: ekf.fuse_baro(cfg, e, z[1], valid)[0], lambda e: e, est)
    if cfg.use_lidar:
        has, _, z, valid = arrived("lidar")
        est = jax.lax.cond(has, lambda e: ekf.fuse_lidar(cfg, e, hf, z[0], valid)[0], lambda e: e, est)
    has, k, z, _ = arrived("imu")
    if clocks["imu"].every_step:
        # an IMU sample in every step (the rollout's steps are ≥ 0): the prediction always runs, so
        # no branch (on a GPU a branch waits for its predicate on the host) and no select either
        # (one more pass over every flight's covariance a step)
        return ekf.predict(cfg, est, z, k)
    return jax.lax.cond(has, lambda e: ekf.predict(cfg, e, z, k), lambda e: e, est)
