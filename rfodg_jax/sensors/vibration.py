"""IMU vibration (optional, off by default): rotor harmonics and band-limited noise added to the
accelerometer and gyro, sampled at the IMU rate so that tones above Nyquist alias as they do on a
real flight controller.

Per IMU sample (interval dt, rotor speeds ω_i in rad/s, i = 1..4)::

    φ_i ← (φ_i + ω_i·dt) mod 2π                                  rotor (shaft) phase
    s_i  = (|ω_i| / ω_ref)^p   (0 for a stopped rotor)            amplitude scale, p = 2: ∝ thrust
    accel += Σ_i Σ_h s_i·A_h·|L(f_ih)|·cos(h·φ_i + ψ_ih + ∠L(f_ih))·d_ih,   f_ih = h·|ω_i|/2π
    gyro  += the same with the gyro amplitudes, phases and directions
    accel += σ_a·s̄·Re z_a,  gyro += σ_g·s̄·Re z_g,   s̄ = mean_i s_i

* Harmonics h = 1..H are multiples of the shaft frequency |ω|/2π (ArduPilot's harmonic notch uses
  the same convention: fundamental RPM/60, then 2×, 3×). With B blades (``blades``, default 2) the
  blade-pass frequency B·|ω|/2π is harmonic h = B. A_h (``accel_harmonic_mps2``,
  ``gyro_harmonic_radps``) is the zero-to-peak amplitude of one rotor's h-th harmonic at the
  reference speed ω_ref, before the IMU's low-pass, as a vector along the unit direction d_ih.
* Directions (drawn once per flight, fixed): blade-pass harmonics (h a multiple of B) are thrust
  ripple along the rotor axis, so the accel direction is mostly body z and the gyro direction (its
  moment about the CoM, arm × axial force) mostly roll/pitch; the other harmonics (1×: mass/
  aerodynamic imbalance) are forces in the rotor plane, so the accel direction is mostly in body
  x–y and the gyro direction (arm × in-plane force) mostly yaw. "Mostly": the off-axis components
  are Gaussian with standard deviation ``off_axis_ratio`` relative to the main axis, then the
  vector is normalised. A rotating imbalance force is thus simplified to a fixed (linear)
  direction, and the accel and gyro phases ψ are drawn independently.
* L is the IMU's on-chip digital low-pass (``lowpass_hz``, ``lowpass_order`` 1 or 2, Butterworth
  magnitude 1/√(1 + (f/f_c)^(2n)) and its phase), applied analytically to each tone at its own
  frequency — exact for a constant speed, quasi-static when the speed changes. The tone is then
  evaluated at the sample time only (no further filtering), so a tone above the Nyquist frequency
  appears at |f − k·f_s| (a 127 Hz blade-pass at 200 Hz shows at 73 Hz). ``lowpass_hz = 0``: none.
* z (per axis, accel and gyro) is a complex Ornstein–Uhlenbeck process with unit stationary
  variance of its real part, discretised exactly at the sample interval:
  z ← ρ·e^{iω₀dt}·z + √(1 − ρ²)·(n₁ + i·n₂), ρ = e^{−λ dt}. Its real part has the autocorrelation
  R(τ) = e^{−λ|τ|}·cos(ω₀τ) whatever dt: for ``noise_band_hz`` = [0, f_hi] a first-order low-pass
  (Gauss–Markov) process with −3 dB cut-off f_hi (λ = 2π·f_hi, ω₀ = 0); for [f_lo, f_hi] with
  f_lo > 0 a resonant (Lorentzian) band centred at (f_lo + f_hi)/2 with half-power points f_lo and
  f_hi (ω₀ = π(f_lo + f_hi), λ = π(f_hi − f_lo); exact for the positive-frequency peak, nearly so
  with its mirror image at −ω₀ unless the band reaches down to 0 Hz). σ (``accel_noise_mps2``, ``gyro_noise_radps``) is
  the standard deviation per axis in the IMU output at the reference speed: the band is the shape
  seen at the output, the low-pass L is not applied to it again.
* The noise is scaled by the mean rotor scale s̄, so nothing vibrates while the rotors are stopped.

Sources of the defaults (amplitudes are not copied from one log; how each number was chosen):

* PX4 User Guide, "Log Analysis using Flight Review › Vibration"
  (https://docs.px4.io/main/en/log/flight_review.html): in the Raw Acceleration plot "if the
  z-axis graph is touching the x/y-axis graph during hover or slow flight, the vibration levels
  are too high" — in hover z reads about −g (PX4's FRD frame) and x, y about 0, so (our reading)
  the bands touch when the vibration envelopes of z and x/y are each about g/2 = 4.9 m/s²
  (≈ 9.8 m/s² peak-to-peak); the accel PSD of a DJI F450 shows "the blade passing frequency of
  the propellers at around 100 Hz"; a loose landing gear shows as a 50 Hz peak.
* PX4 Flight Review source (github.com/PX4/flight_review, app/plot_app/configured_plots.py):
  the "Vibration Metrics" plot of ``vehicle_imu_status.accel_vibration_metric`` is shaded green
  below 4.905 m/s² (g/2), orange to 9.81 m/s² (g), red above. The metric
  (PX4-Autopilot src/modules/sensors/vehicle_imu/VehicleIMU.cpp) is the exponential average
  0.99·m + 0.01·‖a_k − a_{k−1}‖ over consecutive IMU samples, i.e. the mean ‖Δa‖.
* ArduPilot "Measuring Vibration" (https://ardupilot.org/copter/docs/common-measuring-vibration.html):
  VIBE (standard deviation of the accelerometer, m/s²) below 15 m/s² is normal for a 3DR IRIS,
  occasionally peaking at 30; levels above 30 m/s² may have problems and above 60 m/s² nearly
  always do. (This 30 m/s² figure is ArduPilot's, on its VIBE metric, not a PX4 threshold.)
* PX4 User Guide, "MC Filter Tuning & Control Latency"
  (https://docs.px4.io/main/en/config_mc/filter_tuning.html): PX4 disables the gyro's on-chip DLPF
  where it can; where it cannot, it is set to a 98 Hz cut-off sampled at 1 kHz. InvenSense
  RM-MPU-6000A-00 (MPU-6000/6050 register map), register 26, DLPF_CFG = 2: gyro 98 Hz, accel
  94 Hz bandwidth. The datasheet gives bandwidth and delay, not the filter order: the first-order
  default here is an assumption.
* The defaults describe a quiet, well-isolated 1.5 kg quadrotor at hover: ω_ref = 794 rad/s is
  the hover speed √(m·g / (4·k_η)) of the default vehicle (1.5 kg, k_η = 5.84e-6 N/(rad/s)², the
  3DR Iris of PX4 SITL): ≈ 7600 RPM, shaft 126 Hz, blade-pass 253 Hz, read at 200 Hz as 74, 53 and
  (3×) 21 Hz. Set it to your vehicle's hover speed if you change the vehicle. Accel per rotor
  0.4 / 1.0 / 0.2 m/s² at 1× / 2× / 3× plus 0.3 m/s² of noise give, with four rotors within a few
  % of ω_ref at 200 Hz, a PX4 vibration metric of about 1.1 m/s² (green, under 4.905), RMS 0.41 /
  0.41 / 0.57 m/s² on x / y / z and a z peak-to-peak of about 3.6 m/s² over 10 s — inside the
  "z touches x/y" rule and far below ArduPilot's 15 m/s² "normal" VIBE: the quiet end of both
  scales. Everything is linear in the amplitudes and σ: scaling them all by 4.4 puts the PX4 metric
  at the green/orange boundary. (PX4 evaluates its metric on interval averages of the raw samples
  — delta velocity / dt at IMU_INTEG_RATE — which damp high frequencies more than these point
  samples do, so the comparison is indicative.) The gyro amplitudes are a rigid-body consistency
  estimate for the default vehicle (m = 1.5 kg, arm 0.25 m, I = 0.029 / 0.055 kg·m²) at ω_ref, not
  a measurement: rate amplitude ≈ m·a·r / (I·2πf) with r = arm/√2 about roll/pitch for the axial
  2× term and r = arm about yaw for the in-plane 1× and 3× terms, giving 0.0035 / 0.006 /
  0.0006 rad/s; the gyro noise (0.004 rad/s) is of the same order, an engineering choice.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from rfodg_jax.core.config import boolean, finite_vector, read_number
from rfodg_jax.core.errors import ConfigError
from rfodg_jax.core.math3d import fnorm, fsum
from rfodg_jax.core.pytree import pytree_dataclass

N_ROTORS = 4
_TWO_PI = 2.0 * math.pi
_KEYS = (
    "enabled",
    "blades",
    "reference_rotor_speed_radps",
    "amplitude_speed_exponent",
    "accel_harmonic_mps2",
    "gyro_harmonic_radps",
    "off_axis_ratio",
    "accel_noise_mps2",
    "gyro_noise_radps",
    "noise_band_hz",
    "lowpass_hz",
    "lowpass_order",
)


@dataclasses.dataclass(frozen=True)
class VibrationConfig:
    enabled: bool = False
    blades: int = 2  # blades per rotor: the blade-pass frequency is harmonic h = blades
    reference_rotor_speed_radps: float = 794.0  # the amplitudes and σ hold here (default vehicle hover)
    amplitude_speed_exponent: float = 2.0  # amplitudes ∝ (|ω| / ω_ref)^p; 2: ∝ thrust; 0: constant
    accel_harmonic_mps2: tuple = (0.4, 1.0, 0.2)  # per rotor, zero-to-peak, harmonics 1×, 2×, 3× of the shaft
    gyro_harmonic_radps: tuple = (0.0035, 0.006, 0.0006)
    off_axis_ratio: float = 0.3  # off-axis spread of the per-flight random directions
    accel_noise_mps2: float = 0.3  # band-limited noise, σ per axis in the output
    gyro_noise_radps: float = 0.004
    noise_band_hz: tuple = (0.0, 98.0)  # [0, f]: first-order low-pass; [lo, hi]: resonant band
    lowpass_hz: float = 98.0  # on-chip DLPF applied to the harmonics (MPU-6000 DLPF_CFG 2); 0: none
    lowpass_order: int = 1  # 1 or 2 (Butterworth magnitude)

    @classmethod
    def from_cfg(cls, c, where: str) -> VibrationConfig:
        """From a mapping (Hydra node or dict) at ``{where}.vibration``; None → disabled defaults."""
        if c is None:
            return cls()
        at = f"{where}.vibration"
        unknown = sorted(set(c.keys()) - set(_KEYS))
        if unknown:
            raise ConfigError(f"{at}: unknown key(s) {unknown}; known: {list(_KEYS)}")
        d = cls()

        def num(k, strict=False):
            return read_number(c, k, getattr(d, k), at, positive=strict)

        def vec(k):
            v = c.get(k, getattr(d, k))
            return finite_vector(() if v is None else v, f"{at}.{k}", lo=0.0, what="one per harmonic 1, 2, ...")

        def integer(k, allowed=None):
            v = c.get(k, getattr(d, k))
            if isinstance(v, bool) or not isinstance(v, int) or v < 1 or (allowed and v not in allowed):
                want = f"one of {list(allowed)}" if allowed else "an integer ≥ 1"
                raise ConfigError(f"{at}.{k} must be {want}, got {v!r}")
            return int(v)

        enabled = boolean(c.get("enabled", d.enabled), f"{at}.enabled")
        band = finite_vector(c.get("noise_band_hz", d.noise_band_hz), f"{at}.noise_band_hz", 2, what="low high, Hz")
        if not (0 <= band[0] < band[1]):
            raise ConfigError(f"{at}.noise_band_hz must be [low, high] with 0 ≤ low < high, got {list(band)}")
        return cls(
            enabled=enabled,
            blades=integer("blades"),
            reference_rotor_speed_radps=num("reference_rotor_speed_radps", strict=True),
            amplitude_speed_exponent=num("amplitude_speed_exponent"),
            accel_harmonic_mps2=vec("accel_harmonic_mps2"),
            gyro_harmonic_radps=vec("gyro_harmonic_radps"),
            off_axis_ratio=num("off_axis_ratio"),
            accel_noise_mps2=num("accel_noise_mps2"),
            gyro_noise_radps=num("gyro_noise_radps"),
            noise_band_hz=band,
            lowpass_hz=num("lowpass_hz"),
            lowpass_order=integer("lowpass_order", (1, 2)),
        )

    @property
    def n_harmonics(self) -> int:
        return max(len(self.accel_harmonic_mps2), len(self.gyro_harmonic_radps))

    @property
    def has_noise(self) -> bool:
        return self.accel_noise_mps2 > 0 or self.gyro_noise_radps > 0

    def noise_process(self) -> tuple[float, float]:
        """(λ in 1/s, ω₀ in rad/s) of the noise: autocorrelation σ²·e^{−λ|τ|}·cos(ω₀τ)."""
        lo, hi = self.noise_band_hz
        if lo == 0.0:
            return _TWO_PI * hi, 0.0
        return math.pi * (hi - lo), math.pi * (hi + lo)

    def blade_pass(self, h: int) -> bool:
        """Whether harmonic h (1-based) is a blade-pass harmonic (thrust ripple along the rotor axis)."""
        return h % self.blades == 0

    def lowpass(self, f_hz):
        """(|L(f)|, ∠L(f)) of the on-chip low-pass at frequencies ``f_hz`` (array)."""
        f = jnp.asarray(f_hz, jnp.float32)
        if self.lowpass_hz == 0.0:
            return jnp.ones_like(f), jnp.zeros_like(f)
        x = f / self.lowpass_hz
        if self.lowpass_order == 1:
            return 1.0 / jnp.sqrt(1.0 + x * x), -jnp.arctan(x)
        return 1.0 / jnp.sqrt(1.0 + x**4), -jnp.arctan2(math.sqrt(2.0) * x, 1.0 - x * x)

    def manifest(self) -> dict:
        m = {k: getattr(self, k) for k in _KEYS}
        for k in ("accel_harmonic_mps2", "gyro_harmonic_radps", "noise_band_hz"):
            m[k] = list(m[k])
        if self.enabled:
            lam, w0 = self.noise_process()
            m.update(
                {
                    "harmonics_are": "multiples 1..H of the shaft frequency |ω|/2π; blade-pass = harmonic `blades`",
                    "harmonic_amplitude_is": "per rotor, zero-to-peak, at reference_rotor_speed_radps, before lowpass",
                    "noise_sigma_is": "per axis in the IMU output at reference_rotor_speed_radps",
                    "noise_autocorrelation": "σ²·exp(−λ|τ|)·cos(ω0·τ)",
                    "noise_lambda_per_s": lam,
                    "noise_omega0_radps": w0,
                    "lowpass_magnitude": f"1/sqrt(1+(f/lowpass_hz)^{2 * self.lowpass_order})"
                    if self.lowpass_hz
                    else "none",
                }
            )
        return m


@pytree_dataclass
class VibrationState:
    rotor_phase_rad: jnp.ndarray  # (4,) shaft phases
    accel_phase_rad: jnp.ndarray  # (4, H) per-flight random phase of each rotor's harmonic
    gyro_phase_rad: jnp.ndarray  # (4, H)
    accel_dir: jnp.ndarray  # (4, H, 3) per-flight unit directions, body frame (z: rotor axes)
    gyro_dir: jnp.ndarray  # (4, H, 3)
    noise: jnp.ndarray  # (2, 3, 2): [accel|gyro, axis, real|imag] of the unit complex OU state


def _empty_state() -> VibrationState:
    e = jnp.zeros((0,), jnp.float32)
    return VibrationState(e, e, e, e, e, e)


def _directions(n, az, axial, eps):
    """Unit vectors (4, H, 3) from normals ``n`` (4, H, 3) and azimuths ``az`` (4, H): where
    ``axial`` (H,) mostly ±z, elsewhere mostly in the x–y plane."""
    ax = jnp.stack([eps * n[..., 0], eps * n[..., 1], jnp.ones_like(az)], -1)
    inplane = jnp.stack([jnp.cos(az), jnp.sin(az), eps * n[..., 2]], -1)
    v = jnp.where(axial[None, :, None], ax, inplane)
    return v / fnorm(v, axis=-1, keepdims=True)


def init(cfg: VibrationConfig, key) -> VibrationState:
    """Per-flight random rotor phases, harmonic phases and directions, and a stationary noise state."""
    if not cfg.enabled:
        return _empty_state()
    H = cfg.n_harmonics
    m = N_ROTORS * H
    k1, k2 = jax.random.split(key)
    # one uniform and one normal draw for everything (each random op costs compile time)
    u = jax.random.uniform(k1, (N_ROTORS + 4 * m,), jnp.float32, 0.0, _TWO_PI)
    n = jax.random.normal(k2, (6 * m + 12,), jnp.float32)
    shape = (N_ROTORS, H)
    psi_a, psi_g, az_a, az_g = (u[N_ROTORS + i * m : N_ROTORS + (i + 1) * m].reshape(shape) for i in range(4))
    n_a, n_g = n[: 3 * m].reshape(*shape, 3), n[3 * m : 6 * m].reshape(*shape, 3)
    blade = jnp.array([cfg.blade_pass(h) for h in range(1, H + 1)], bool)
    return VibrationState(
        rotor_phase_rad=u[:N_ROTORS],
        accel_phase_rad=psi_a,
        gyro_phase_rad=psi_g,
        accel_dir=_directions(n_a, az_a, blade, cfg.off_axis_ratio),  # thrust ripple along z, imbalance in-plane
        gyro_dir=_directions(n_g, az_g, ~blade, cfg.off_axis_ratio),  # their moments: roll/pitch, yaw
        noise=(n[6 * m :] if cfg.has_noise else jnp.zeros(12, jnp.float32)).reshape(2, 3, 2),
    )


def _padded(amps, H):
    return jnp.asarray(tuple(amps) + (0.0,) * (H - len(amps)), jnp.float32)


def sample(cfg: VibrationConfig, st: VibrationState, key, rotor_speed_radps, dt_s):
    """(state', accel_add (3,) m/s², gyro_add (3,) rad/s) for one IMU sample ``dt_s`` after the
    previous one, in the body frame (base_link FLU, z along the rotor axes): an IMU mounted with
    rotation Rₘ adds Rₘᵀ·accel_add, Rₘᵀ·gyro_add, as for the specific force. ``rotor_speed_radps``
    (4,): ω of each rotor (T = k_η ω²), sign ignored. Disabled: exact zeros, no random numbers
    drawn, the state returned as is."""
    zero = jnp.zeros(3, jnp.float32)
    if not cfg.enabled:
        return st, zero, zero
    w = jnp.asarray(rotor_speed_radps, jnp.float32).reshape(N_ROTORS)
    dt = jnp.asarray(dt_s, jnp.float32)
    phase = jnp.mod(st.rotor_phase_rad + w * dt, _TWO_PI)
    aw = jnp.abs(w)
    scale = jnp.where(aw > 0, (aw / cfg.reference_rotor_speed_radps) ** cfg.amplitude_speed_exponent, 0.0)
    acc, gyr = zero, zero
    H = cfg.n_harmonics
    if H:
        h = jnp.arange(1, H + 1, dtype=jnp.float32)
        mag, lag = cfg.lowpass(aw[:, None] * h / _TWO_PI)  # (4, H), each tone at its own frequency
        arg = h * phase[:, None] + lag
        amp = scale[:, None] * mag
        ca = amp * _padded(cfg.accel_harmonic_mps2, H) * jnp.cos(arg + st.accel_phase_rad)
        cg = amp * _padded(cfg.gyro_harmonic_radps, H) * jnp.cos(arg + st.gyro_phase_rad)
        acc = fsum(fsum(ca[:, :, None] * st.accel_dir, 0), 0)  # Σ_r Σ_h, in a fixed order
        gyr = fsum(fsum(cg[:, :, None] * st.gyro_dir, 0), 0)
    noise = st.noise
    if cfg.has_noise:
        lam, w0 = cfg.noise_process()
        rho = jnp.exp(-lam * dt)
        q = jnp.sqrt(-jnp.expm1(-2.0 * lam * dt))  # √(1 − ρ²), accurate for small λ·dt
        c, s = jnp.cos(w0 * dt), jnp.sin(w0 * dt)
        n = jax.random.normal(key, (2, 3, 2))
        x, y = noise[..., 0], noise[..., 1]
        noise = jnp.stack([rho * (c * x - s * y) + q * n[..., 0], rho * (s * x + c * y) + q * n[..., 1]], -1)
        sbar = fsum(scale) / scale.shape[0]
        acc = acc + cfg.accel_noise_mps2 * sbar * noise[0, :, 0]
        gyr = gyr + cfg.gyro_noise_radps * sbar * noise[1, :, 0]
    return dataclasses.replace(st, rotor_phase_rad=phase, noise=noise), acc, gyr
