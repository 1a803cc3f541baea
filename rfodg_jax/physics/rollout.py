"""Batched flight simulation: MJX physics under the tracking controller, scanned over time.

Written for one flight (:func:`flight_step`, :func:`init_flight`) and ``vmap``ped over flights; a
time chunk of rows is one ``lax.scan`` (rows) of a ``fori_loop`` (physics steps per row), jitted
once and reused for every chunk and every batch of the same size, so memory is bounded by
(batch × chunk rows), not by the dataset.

Row r holds the state at t = r / row_rate_hz (row 0 is the initial state). A flight whose
collision sphere touches the terrain is marked crashed from that physics step on: its motors stop;
with MJX terrain contact the physics goes on (it lies on the ground) and "touches" means MJX's
contact or the sphere within the tolerance of the same triangle surface (the job's heightfield is
then ``surface="triangles"``, so every terrain query follows the physics); with the height-query
crash check the body is frozen where it touched (nothing else would hold it up).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from rfodg_jax.core import prng
from rfodg_jax.core.heightfield import Heightfield, height_at
from rfodg_jax.core.math3d import euler_zyx, quat_to_rot, rot_to_quat
from rfodg_jax.core.pytree import pytree_dataclass
from rfodg_jax.estimation import ekf, onboard
from rfodg_jax.flights.parametric import reference
from rfodg_jax.physics import aerodynamics, engines, variability
from rfodg_jax.physics import wind as wind_mod
from rfodg_jax.physics.aerodynamics import AeroParams
from rfodg_jax.physics.controller import ControllerParams, control, desired_attitude, feedforward_force
from rfodg_jax.physics.touch import contact_touch, sphere_touch
from rfodg_jax.physics.variability import Hardware, VariabilityConfig
from rfodg_jax.physics.wind import WindConfig
from rfodg_jax.sensors import suite

_STATIC = {"static": True}
WIND_DOMAIN = prng.WIND
FEEDBACKS = ekf.FEEDBACKS


@pytree_dataclass
class StepConfig:
    """Everything a physics step needs besides the model, terrain, controller and flight: the
    compile-time choices (static: a new value compiles a new program) and the vehicle's constants
    that are arrays (leaves: the crash-check distances, m, and the aerodynamics)."""

    sensors: suite.SuiteConfig = dataclasses.field(metadata=_STATIC)
    collision_radius_m: float  # the vehicle's collision sphere
    aero: AeroParams | None = (
        None  # the vehicle's drag (None: none; the job always sets it: scripts/bench.py's baseline)
    )
    touch_tolerance_m: float = 0.0  # slack of the height-query touch test
    engine: str = dataclasses.field(default="mjx", metadata=_STATIC)  # a key of engines.ENGINES
    substeps: int = dataclasses.field(default=1, metadata=_STATIC)  # physics steps per row
    terrain_contact: bool = dataclasses.field(default=False, metadata=_STATIC)  # MJX contact is the crash check
    wind: WindConfig = dataclasses.field(default=WindConfig(), metadata=_STATIC)
    # the onboard EKF (None: none, the est_* row fields are NaN and the controller flies on the truth)
    estimator: ekf.EstimatorConfig | None = dataclasses.field(default=ekf.EstimatorConfig(), metadata=_STATIC)
    feedback: str = dataclasses.field(default="estimate", metadata=_STATIC)  # what the controller reads
    variability: VariabilityConfig = dataclasses.field(default=VariabilityConfig(), metadata=_STATIC)
    physics_rate_hz: float = dataclasses.field(default=200.0, metadata=_STATIC)


@pytree_dataclass
class FlightState:
    data: object  # the engine's data (mjx.Data or rigid_body.RigidBodyData)
    crashed: jnp.ndarray  # bool
    crash_time_s: jnp.ndarray  # float32, NaN until the first touch
    sensors: suite.SuiteState
    estimate: ekf.EkfState | None
    hardware: Hardware
    wind: wind_mod.WindState | None = None  # None: still air


def init_flight(model, cp: ControllerParams, sc: StepConfig, traj, flight_key) -> FlightState:
    """A flight on its reference at t = 0: position, velocity, attitude and body rates of the
    reference, motors already at their feed-forward thrusts (no start-up transient), the onboard
    estimate off the truth by an error drawn from its own initial covariance."""
    ref = reference(traj, jnp.float32(0.0))
    Rd, Wd = desired_attitude(cp, ref, feedforward_force(cp, ref))
    Rd, Wd = desired_attitude(cp, ref, feedforward_force(cp, ref, rot_to_quat(Rd)))  # with its drag
    d = engines.get(sc.engine).make_data(model)
    qpos = d.qpos.at[0:3].set(ref.p_m).at[3:7].set(rot_to_quat(Rd))
    qvel = d.qvel.at[0:3].set(ref.v_mps).at[3:6].set(Wd)
    u0 = control(cp, ref, ref.p_m, rot_to_quat(Rd), ref.v_mps, Wd)
    act = u0[: model.na] if model.na else d.act
    d = d.replace(qpos=qpos, qvel=qvel, ctrl=u0, act=act)
    wind = wind_mod.draw(sc.wind, prng.domain_key(flight_key, prng.WIND)) if sc.wind.enabled else None
    hw = variability.draw(sc.variability, prng.domain_key(flight_key, prng.VARIABILITY))
    est = None
    if sc.estimator is not None:
        est_key = prng.domain_key(flight_key, prng.ESTIMATOR)
        est = ekf.init(sc.estimator, est_key, ref.p_m, ref.v_mps, rot_to_quat(Rd), Wd)
    sensors = suite.init(sc.sensors, flight_key, hw)
    return FlightState(d, jnp.array(False), jnp.array(jnp.nan, jnp.float32), sensors, est, hw, wind)


@functools.partial(jax.jit, static_argnames=("wind_cfg",))
def draw_winds(wind_cfg: WindConfig, flight_keys) -> wind_mod.WindParams:
    """The wind parameters init_flight draws for each flight (batched)."""
    return jax.vmap(lambda k: wind_mod.draw(wind_cfg, prng.domain_key(k, prng.WIND)).params)(flight_keys)


@functools.partial(jax.jit, static_argnames=("var_cfg",))
def draw_hardware(var_cfg: VariabilityConfig, flight_keys) -> Hardware:
    """The hardware init_flight draws for each flight (batched)."""
    return jax.vmap(lambda k: variability.draw(var_cfg, prng.domain_key(k, prng.VARIABILITY)))(flight_keys)


def _rotor_thrust(model, d):
    """The rotors' thrusts in commanded newtons: the motor states, or the commands without lag."""
    return d.act[:4] if model.na else d.ctrl


def _crash_check(sc: StepConfig, hf: Heightfield, crashed, new):
    """(state after the step, touching now, touching for the first time) — and, without terrain
    contact, a first touch stops the body where it is."""
    if sc.terrain_contact:
        # MuJoCo's own contact (of the positions the step started from) or the sphere within the
        # tolerance of the same triangles at the new positions: a bounce is always flagged
        touch = contact_touch(new, sc.touch_tolerance_m) | sphere_touch(
            hf, new.qpos[0:3], sc.collision_radius_m, sc.touch_tolerance_m
        )
    else:
        ground = height_at(hf, new.qpos[0], new.qpos[1])
        touch = new.qpos[2] - sc.collision_radius_m <= ground + sc.touch_tolerance_m
    newly = touch & ~crashed
    if not sc.terrain_contact:
        new = new.replace(qvel=jnp.where(newly, 0.0, new.qvel))
    return new, touch, newly


def _row(sc: StepConfig, hf: Heightfield, d, crashed, ref, wind_w, est, sensors, qacc) -> dict:
    """The row of quantities at t: the truth of the state ``d`` the step started from, the reference,
    the wind, the onboard estimate (NaN without one) and the sensors' latest samples."""
    nan = lambda n: jnp.full(n, jnp.nan, jnp.float32)
    R = quat_to_rot(d.qpos[3:7])
    return {
        "pos_m": d.qpos[0:3],
        "quat_wxyz": d.qpos[3:7],
        "vel_mps": d.qvel[0:3],  # free joint: linear velocity in the world frame
        "omega_radps": d.qvel[3:6],  # free joint: angular velocity in the body frame
        "rpy_rad": euler_zyx(R),
        "terrain_m": height_at(hf, d.qpos[0], d.qpos[1]),
        "crashed": crashed,
        "ref_pos_m": ref.p_m,
        "wind_mps": wind_w,
        "est_pos_m": est.p_w if est is not None else nan(3),
        "est_vel_mps": est.v_w if est is not None else nan(3),
        "est_quat_wxyz": est.q_wxyz if est is not None else nan(4),
        "est_pos_std_m": ekf.pos_std_m(est) if est is not None else nan(3),
        **suite.row(sc.sensors, sensors, d.qpos, d.qvel, qacc),
    }


def flight_step(model, hf: Heightfield, cp: ControllerParams, sc: StepConfig, traj, state: FlightState, step_index):
    """Advance one flight by one physics step from t = step_index · dt.

    Returns (state at t + dt, the row of quantities at t: truth at t, the onboard estimate at t and
    every sensor's latest sample with a stamp ≤ t)."""
    engine = engines.get(sc.engine)
    wind_cfg, terrain_contact = sc.wind, sc.terrain_contact
    dt = engine.timestep_s(model)
    t = step_index.astype(jnp.float32) * dt
    d = state.data
    est = state.estimate
    ref = reference(traj, t)
    if sc.feedback == "truth" or est is None:
        u = control(cp, ref, d.qpos[0:3], d.qpos[3:7], d.qvel[0:3], d.qvel[3:6])
    else:
        u = control(cp, ref, est.p_w, est.q_wxyz, est.v_w, est.omega_b)
    u = jnp.where(state.crashed, 0.0, u)
    wind_state, wind_w = state.wind, jnp.zeros(3, jnp.float32)
    if wind_cfg.enabled:
        wind_state, wind_w = wind_mod.step(
            wind_cfg, state.wind, step_index, dt, t, d.qpos[0:3], d.qvel[0:3], height_at(hf, d.qpos[0], d.qpos[1])
        )
    if sc.aero is not None:  # the airframe's drag on the air-relative velocity (still air: wind 0), at the CoM
        f_w, tq_w = aerodynamics.wrench_w(
            sc.aero, d.qpos[3:7], d.qvel[0:3], d.qvel[3:6], _rotor_thrust(model, d), wind_w
        )
        f_w, tq_w = jnp.where(state.crashed, 0.0, f_w), jnp.where(state.crashed, 0.0, tq_w)
        d = d.replace(xfrc_applied=d.xfrc_applied.at[1, 0:3].set(f_w).at[1, 3:6].set(tq_w))
    flown = engine.with_hardware(model, state.hardware) if sc.variability.enabled else model
    new = engine.step(flown, d.replace(ctrl=u))
    qacc = new.qacc  # accelerations at t, from the forward dynamics the step integrated
    if not terrain_contact:  # nothing holds a crashed body: keep it where it touched
        new = new.replace(qpos=jnp.where(state.crashed, d.qpos, new.qpos), qvel=jnp.where(state.crashed, 0.0, new.qvel))
        qacc = jnp.where(state.crashed, 0.0, qacc)
    new, touch, newly = _crash_check(sc, hf, state.crashed, new)
    crash_time = jnp.where(newly, t + dt, state.crash_time_s)
    sensors = suite.step(
        sc.sensors,
        hf,
        state.sensors,
        step_index,
        d.qpos,
        d.qvel,
        new.qpos,
        new.qvel,
        qacc,
        wind_w,
        aerodynamics.rotor_speed_radps(sc.aero, _rotor_thrust(model, d)) if sc.aero is not None else None,
    )
    new_est = est
    if est is not None:
        new_est = onboard.step(sc.estimator, sc.sensors, sc.physics_rate_hz, hf, est, sensors.channels, step_index)
    row = _row(sc, hf, d, state.crashed, ref, wind_w, est, sensors, qacc)
    return FlightState(new, state.crashed | touch, crash_time, sensors, new_est, state.hardware, wind_state), row


@functools.partial(jax.jit, static_argnames=("n_rows", "pack"))
def simulate_chunk(model, hf, cp, trajs, states, row0, sc: StepConfig, *, n_rows: int, pack=None):
    """Simulate ``n_rows`` rows of a batch from row ``row0`` (``sc.substeps`` physics steps a row).

    Returns (states, rows) with rows[name] shaped (n_rows, batch, ...). ``pack`` (a function of one
    row {name: (batch, ...)} to one (batch, words) array, e.g. :func:`rfodg_jax.job.batches.pack_row`)
    packs each row as the scan makes it, and rows is then one (words, batch, n_rows) array: the
    scan stores one array a step instead of one per field, and the flight-major layout the host
    wants is made here, on the device."""
    vstep = jax.vmap(functools.partial(flight_step, model, hf, cp, sc), in_axes=(0, 0, None))

    def one_row(states, r):
        k0 = r * sc.substeps
        states, rows = vstep(trajs, states, k0)  # the row's own step records the row
        if sc.substeps > 1:  # JAX traces a loop of no turns too: a whole second step's trace (3 s) for nothing
            states = jax.lax.fori_loop(1, sc.substeps, lambda i, s: vstep(trajs, s, k0 + i)[0], states)
        return states, rows if pack is None else pack(rows)

    states, rows = jax.lax.scan(one_row, states, row0 + jnp.arange(n_rows, dtype=jnp.int32))
    return states, rows if pack is None else jnp.transpose(rows, (2, 1, 0))


@jax.jit
def init_flights(model, cp, sc: StepConfig, trajs, flight_keys):
    return jax.vmap(lambda tr, k: init_flight(model, cp, sc, tr, k))(trajs, flight_keys)
