"""What the arm's sensors report: joint torques τ_m, encoder angles q and velocities q̇.

Torque sensor, per joint i and sample k (all terms optional, zero by default):

    τ_m[k, i] = Q_τ( τ_cmd[k, i] + b_i + w[k, i] + e[k, i] )

- e, the paper's error: e[k, i] = (X / 100) · R_i · u[k, i], X = `error_percent`, R_i the
  sensor's range [Nm] (`torque_range`, default the URDF effort limits) and u i.i.d. per joint
  and sample, uniform on [−1, 1] (`error_dist='uniform'`, so |e| ≤ X % of the range), or
  standard normal (`error_dist='gaussian'`, so X % of the range is the standard deviation).
  The paper adds its error to τ_ext; τ̂_ext = … − τ_m, so an error on τ_m is the same error
  on the estimated τ_ext with the sign flipped, and both distributions are symmetric.
  `error_bandwidth_hz` = f_c > 0 makes u band-limited instead of white, with the same
  marginal distribution: z is a unit-variance Gaussian AR(1) process,
  z[k] = a z[k−1] + √(1 − a²) ν[k], a = exp(−2π f_c dt), z[0] ~ N(0, 1), and u = z
  (gaussian) or u = erf(z / √2) (uniform on [−1, 1], still |e| ≤ X % of the range).
  White noise at 1 kHz passes the momentum observer almost unfiltered (K dt ≈ 1), while
  model and calibration errors of a real arm are slow; the paper does not say which it used.
- b: constant bias [Nm] per joint (`tau_bias`); w: white Gaussian noise with standard
  deviation `tau_noise_std` [Nm]; Q_τ: rounding to multiples of `tau_quantum` [Nm].

Encoders: q_m = Q_q(q) rounded to multiples of `encoder_quantum` [rad];
q̇_m = q̇ + white Gaussian noise of standard deviation `velocity_noise_std` [rad/s].

Noise comes from numpy Generators spawned from the run's seed (one per error source), so
a seed reproduces a run bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detector.errors import ConfigError


def per_joint(x: object, n: int, field: str) -> np.ndarray:
    """(n,) finite values from one number or one per joint of the scenario's `field`
    (e.g. 'sensors.tau_bias'), else ConfigError naming it and the joint count."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ConfigError(f"{field} must be a number or {n} numbers (one per joint), got {x!r}")
    return a


@dataclass
class SensorModel:
    """Sensor error models of one arm; `error_percent` may be changed between samples."""

    torque_range: np.ndarray  # (n,) [Nm]
    error_percent: float = 0.0
    error_dist: str = "uniform"
    error_bandwidth_hz: float = 0.0
    dt: float = 1e-3
    tau_bias: np.ndarray | float = 0.0
    tau_noise_std: np.ndarray | float = 0.0
    tau_quantum: float = 0.0
    encoder_quantum: float = 0.0
    velocity_noise_std: float = 0.0

    def __post_init__(self) -> None:
        n = len(np.atleast_1d(self.torque_range))
        self.torque_range = per_joint(self.torque_range, n, "sensors.torque_range")
        if np.any(self.torque_range <= 0):
            raise ConfigError(f"sensors.torque_range must be > 0, got {self.torque_range}")
        self.tau_bias = per_joint(self.tau_bias, n, "sensors.tau_bias")
        self.tau_noise_std = per_joint(self.tau_noise_std, n, "sensors.tau_noise_std")
        if self.error_dist not in ("uniform", "gaussian"):
            raise ConfigError(f"sensors.error_dist must be 'uniform' or 'gaussian', "
                              f"got {self.error_dist!r}")
        for name in ("error_percent", "tau_quantum", "encoder_quantum", "velocity_noise_std",
                     "error_bandwidth_hz"):
            if getattr(self, name) < 0:
                raise ConfigError(f"sensors.{name} must be >= 0, got {getattr(self, name)}")
        self.n = n
        self._has_white = bool(np.any(self.tau_noise_std > 0))
        self._ar = float(np.exp(-2 * np.pi * self.error_bandwidth_hz * self.dt))
        self._erf = None  # SciPy's erf, imported only by the model that maps through it
        if self.error_bandwidth_hz > 0 and self.error_dist == "uniform":
            from scipy.special import erf  # (importing SciPy costs a process ~0.6 s)

            self._erf = erf
        self.reset()

    def reset(self) -> None:
        """Forget the band-limited error's state (it restarts from its stationary law)."""
        self._z: np.ndarray | None = None

    def measure(self, rngs: tuple[np.random.Generator, ...], q: np.ndarray, dq: np.ndarray,
                tau_cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_m, q̇_m, τ_m) from the true q, q̇ and the applied torque, each (n,).

        `rngs`: three independent generators (paper error, torque white noise, velocity
        noise), so that switching one error source on or off never shifts the others'
        random numbers. A stream is drawn from only while its level is non-zero.
        """
        n = self.n
        rng_e, rng_w, rng_v = rngs
        tau = tau_cmd + self.tau_bias
        if self._has_white:
            tau = tau + self.tau_noise_std * rng_w.standard_normal(n)
        if self.error_percent > 0:
            if self.error_bandwidth_hz > 0:
                nu = rng_e.standard_normal(n)
                a = self._ar
                self._z = nu if self._z is None else a * self._z + np.sqrt(1 - a * a) * nu
                u = self._erf(self._z / np.sqrt(2.0)) if self._erf is not None else self._z
            else:
                u = rng_e.uniform(-1.0, 1.0, n) if self.error_dist == "uniform" else \
                    rng_e.standard_normal(n)
            tau = tau + (self.error_percent / 100.0) * self.torque_range * u
        if self.tau_quantum > 0:
            tau = np.round(tau / self.tau_quantum) * self.tau_quantum
        q_m = np.round(q / self.encoder_quantum) * self.encoder_quantum \
            if self.encoder_quantum > 0 else q
        dq_m = dq + self.velocity_noise_std * rng_v.standard_normal(n) \
            if self.velocity_noise_std > 0 else dq
        return q_m, dq_m, tau
