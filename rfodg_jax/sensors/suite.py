"""The sensor suite inside the physics scan: every sensor on the one simulation clock.

Each physics step [t_i, t_{i+1}) asks every sensor's :class:`~rfodg_jax.sensors.schedule.Clock`
whether a sample falls in it; the sample is taken from the true state interpolated to its stamp
(:mod:`~rfodg_jax.sensors.truth`) with the key fold_in(sensor key, k), so noise depends on
(seed, flight, sensor, sample index) only: reproducible, and independent between flights and
sensors. Rows hold each sensor's latest sample (zero-order hold) and its sample index, from which
the host writes the float64 stamp k / rate_hz. A sample stamped exactly at a row's time is in that
row; one stamped inside a step waits ("pending") until the next step, so no row shows a sample
from its future. A dropped sample is NaN and keeps the index (stamp) of the last good one.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from rfodg_jax.core import prng
from rfodg_jax.core.heightfield import Heightfield
from rfodg_jax.core.pytree import pytree_dataclass
from rfodg_jax.sensors import barometer, dropout, gps, imu, lidar
from rfodg_jax.sensors.camera import CameraConfig
from rfodg_jax.sensors.schedule import Clock
from rfodg_jax.sensors.truth import Truth, at_state, interpolate, specific_force_b

SENSOR_DOMAIN = prng.SENSORS  # the sensors' random domain (rfodg_jax/core/prng.py)
NAMES = ("imu", "gps", "baro", "lidar")
_MODULES = {"imu": imu, "gps": gps, "baro": barometer, "lidar": lidar}
WIDTH = {"imu": 6, "gps": 3, "baro": 2, "lidar": 1}


@dataclasses.dataclass(frozen=True)
class SuiteConfig:
    """Static (hashable) configuration of all sensors; part of the jitted function's signature."""

    imu: imu.ImuConfig
    gps: gps.GpsConfig
    baro: barometer.BaroConfig
    lidar: lidar.LidarConfig
    camera: CameraConfig
    clocks: tuple  # Clock per NAMES entry

    @classmethod
    def from_cfg(cls, c, physics_rate_hz: float, row_rate_hz: float) -> SuiteConfig:
        parts = {
            "imu": imu.ImuConfig.from_cfg(c.imu),
            "gps": gps.GpsConfig.from_cfg(c.gps),
            "baro": barometer.BaroConfig.from_cfg(c.baro),
            "lidar": lidar.LidarConfig.from_cfg(c.lidar),
        }
        clocks = tuple(Clock.make(parts[n].rate_hz, physics_rate_hz, f"sensors.{n}") for n in NAMES)
        return cls(**parts, camera=CameraConfig.from_cfg(c.camera, row_rate_hz), clocks=clocks)

    def get(self, name):
        return getattr(self, name)

    def manifest(self, row_rate_hz: float) -> tuple[dict, list]:
        """(sensors block, tf list) for manifest.json."""
        out = {}
        for n in NAMES:
            s = self.get(n)
            m = s.manifest()
            mount = getattr(s, "mount", None)
            m["T_base_sensor"] = (mount.matrix if mount else jnp.eye(4)).ravel().tolist()
            if mount:
                m["frame_id"] = mount.child
            out[n] = m
        cam = self.camera.manifest(row_rate_hz)
        cam["T_base_sensor"] = self.camera.T_base_optical().ravel().tolist()
        cam["T_base_sensor_is"] = "base_link → camera_optical_frame"
        out["camera"] = cam
        tf = [
            self.imu.mount.tf(),
            self.gps.mount.tf(),
            self.lidar.mount.tf(),
            self.camera.mount.tf(),
            self.camera.optical_mount.tf(),
        ]
        return out, tf


@pytree_dataclass
class Channel:
    """One sensor's model state and its sample hold."""

    model: object
    held: jnp.ndarray  # latest sample (NaN while dropped)
    held_k: jnp.ndarray  # int32 index of the latest good sample, -1 before the first
    pend: jnp.ndarray
    pend_k: jnp.ndarray
    pend_dropped: jnp.ndarray
    has_pend: jnp.ndarray
    until_k: jnp.ndarray  # dropout lasts while k < until_k


@pytree_dataclass
class SuiteState:
    keys: jnp.ndarray  # (2·len(NAMES), 2): per sensor a noise key, then per sensor a dropout key
    channels: dict  # name → Channel


def init(cfg: SuiteConfig, flight_key, hardware=None) -> SuiteState:
    """The sensors of one flight at turn-on; ``hardware`` (:class:`rfodg_jax.physics.variability.Hardware`,
    None: nominal) gives the flight's own IMU misalignment and scale factors and antenna position."""
    base = prng.domain_key(flight_key, SENSOR_DOMAIN)
    keys = jax.vmap(lambda j: jax.random.fold_in(base, j))(jnp.arange(2 * len(NAMES), dtype=jnp.uint32))
    chans = {}
    for i, n in enumerate(NAMES):
        k_init = jax.random.fold_in(keys[i], 0x7FFFFFFF)  # not a sample index
        w = WIDTH[n]
        # Explicit dtypes: a weakly typed carry would change type after the first scan and force a
        # second compilation of the whole rollout.
        nan = jnp.full((w,), jnp.nan, jnp.float32)
        chans[n] = Channel(
            _MODULES[n].init(cfg.get(n), k_init, hardware)
            if n in ("imu", "gps")
            else _MODULES[n].init(cfg.get(n), k_init),
            nan,
            jnp.int32(-1),
            nan,
            jnp.int32(-1),
            jnp.array(False),
            jnp.array(False),
            jnp.int32(0),
        )
    return SuiteState(keys, chans)


def _sample(cfg: SuiteConfig, name: str, model, key, truth: Truth, hf: Heightfield):
    mod, c = _MODULES[name], cfg.get(name)
    if name == "lidar":
        return mod.sample(c, model, key, truth, hf)
    return mod.sample(c, model, key, truth)


def step(
    cfg: SuiteConfig,
    hf: Heightfield,
    st: SuiteState,
    step_index,
    qpos0,
    qvel0,
    qpos1,
    qvel1,
    qacc,
    air_w=None,
    rotor_speed_radps=None,
) -> SuiteState:
    """Advance all sensors over the physics step [t_i, t_{i+1}) (t_i = step_index · dt); ``air_w``
    is the wind at the vehicle during the step (world, m/s; zeros in still air)."""
    chans = {}
    for i, n in enumerate(NAMES):
        ch = st.channels[n]
        # Samples from inside the previous step are now in the past: hold them.
        held = jnp.where(ch.has_pend, jnp.where(ch.pend_dropped, jnp.nan, ch.pend), ch.held)
        held_k = jnp.where(ch.has_pend & ~ch.pend_dropped, ch.pend_k, ch.held_k)

        clock = cfg.clocks[i]
        has, k, alpha = clock.sample_in_step(step_index)

        def take(ch=ch, i=i, n=n, clock=clock, k=k, alpha=alpha):
            truth = interpolate(qpos0, qvel0, qpos1, qvel1, qacc, alpha, air_w, rotor_speed_radps)
            model, meas = _sample(cfg, n, ch.model, jax.random.fold_in(st.keys[i], k), truth, hf)
            k_drop = jax.random.fold_in(st.keys[len(NAMES) + i], k)  # only drawn from if dropouts are on
            dropped, until_k = dropout.step(cfg.get(n).dropout, ch.until_k, k, clock.rate_hz, k_drop)
            return model, meas.astype(jnp.float32), dropped, until_k

        def skip(ch=ch):
            return ch.model, jnp.full(ch.held.shape, jnp.nan, jnp.float32), jnp.array(False), ch.until_k

        # The clock is the same for every flight of a batch (the predicate is not batched), so
        # under vmap this stays a real branch: a 5 Hz GPS costs 5 samples a second, not 200. A
        # sensor at the physics rate samples in every step, so it takes no branch: on a GPU each
        # branch waits for its predicate on the host.
        if clock.every_step:
            model, meas, dropped, until_k = take()
        else:
            model, meas, dropped, until_k = jax.lax.cond(has, take, skip)
        now = has & (alpha == 0.0)
        later = has & (alpha > 0.0)
        value = jnp.where(dropped, jnp.nan, meas)
        chans[n] = Channel(
            model=model,
            held=jnp.where(now, value, held),
            held_k=jnp.where(now & ~dropped, k, held_k),
            pend=jnp.where(later, meas, ch.pend),
            pend_k=jnp.where(later, k, ch.pend_k),
            pend_dropped=jnp.where(later, dropped, ch.pend_dropped),
            has_pend=later,
            until_k=until_k,
        )
    return SuiteState(st.keys, chans)


def row(cfg: SuiteConfig, st: SuiteState, qpos, qvel, qacc) -> dict:
    """The sensor part of a row: held samples and their indices, and the truth specific force."""
    out = {}
    for n in NAMES:
        ch = st.channels[n]
        out[f"{n}_meas"] = ch.held
        out[f"{n}_k"] = ch.held_k
    out["gt_specific_force_mps2"] = specific_force_b(at_state(qpos, qvel, qacc))
    return out
