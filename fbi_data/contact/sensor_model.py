"""Model of the real tactile hardware (RunesKee piezoresistive taxels) applied to engine forces.

Pipeline, in this order (see ``docs/contact-model.md``): resample from the trajectory rate to the
sensor rate by zero-order hold, add Gaussian noise, clamp to the range, quantise to the resolution,
then force dead taxels to 0 and stuck taxels to a constant. Random choices come from one seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SensorModelConfig:
    """Real-sensor parameters (defaults: the paper's hardware, 0 to 5 N, 0.1 N, 20 Hz)."""

    force_max: float = 5.0
    """Upper end of the range (N); readings are clamped to [0, force_max]."""
    resolution: float = 0.1
    """Quantisation step (N): readings are rounded to the nearest multiple."""
    rate_hz: float = 20.0
    """Sensor sampling rate (Hz)."""
    noise_std: float = 0.02
    """Standard deviation (N) of the additive Gaussian noise (before clamping and quantisation)."""
    dead_fraction: float = 0.0
    """Fraction of taxels that always read 0."""
    stuck_fraction: float = 0.0
    """Fraction of taxels that always read one constant, drawn uniformly on the quantised range."""
    seed: int = 0
    """Seed of the noise and of the choice of dead and stuck taxels."""

    def __post_init__(self) -> None:
        for name in ("force_max", "resolution", "rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SensorModelConfig.{name} must be > 0, got {value!r}")
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"SensorModelConfig.noise_std must be >= 0, got {self.noise_std!r}")
        for name in ("dead_fraction", "stuck_fraction"):
            value = getattr(self, name)
            if not (0.0 <= value <= 1.0):
                raise ValueError(f"SensorModelConfig.{name} must be in [0, 1], got {value!r}")
        if self.dead_fraction + self.stuck_fraction > 1.0:
            raise ValueError("SensorModelConfig.dead_fraction + stuck_fraction must be <= 1")


@dataclass
class SensorReadings:
    """Sensor-model output for S samples and K taxels."""

    time: np.ndarray
    """(S,) s sample times from the first trajectory frame: s / rate_hz."""
    source_frame: np.ndarray
    """(S,) int: trajectory frame each sample holds (zero-order hold)."""
    force: np.ndarray
    """(S, K) float32 N readings."""
    dead: np.ndarray
    """(K,) bool dead taxels."""
    stuck: np.ndarray
    """(K,) bool stuck taxels."""


def resample_zero_order_hold(num_frames: int, source_rate_hz: float, target_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Sample times (S,) s at ``target_rate_hz`` covering the trajectory, and the frame each holds.

    Frame ``i`` is at ``i / source_rate_hz``; sample ``s`` at ``s / target_rate_hz`` takes the last frame
    at or before it: ``floor(s * source_rate_hz / target_rate_hz)`` (with a 1e-9 tolerance for rounding).
    """
    if num_frames < 1 or not (source_rate_hz > 0 and target_rate_hz > 0):
        raise ValueError("resample_zero_order_hold: need num_frames >= 1 and positive rates")
    duration = (num_frames - 1) / source_rate_hz
    num_samples = math.floor(duration * target_rate_hz + 1e-9) + 1
    times = np.arange(num_samples) / target_rate_hz
    frames = np.minimum(np.floor(times * source_rate_hz + 1e-9).astype(np.int64), num_frames - 1)
    return times, frames


def apply_sensor_model(force: np.ndarray, source_rate_hz: float, cfg: SensorModelConfig | None = None) -> SensorReadings:
    """Real-sensor readings from engine forces ``force (T, K) N`` sampled at ``source_rate_hz``."""
    cfg = SensorModelConfig() if cfg is None else cfg
    force = np.asarray(force, dtype=np.float64)
    if force.ndim != 2:
        raise ValueError(f"apply_sensor_model: force must be (T, K), got {force.shape}")
    rng = np.random.default_rng(cfg.seed)
    times, frames = resample_zero_order_hold(len(force), source_rate_hz, cfg.rate_hz)
    reading = force[frames] + rng.normal(0.0, cfg.noise_std, size=(len(frames), force.shape[1])) * (cfg.noise_std > 0)
    reading = np.round(np.clip(reading, 0.0, cfg.force_max) / cfg.resolution) * cfg.resolution
    reading = np.minimum(reading, cfg.force_max)  # rounding cannot leave the range
    K = force.shape[1]
    order = rng.permutation(K)
    n_dead = round(cfg.dead_fraction * K)
    n_stuck = round(cfg.stuck_fraction * K)
    dead = np.zeros(K, bool)
    stuck = np.zeros(K, bool)
    dead[order[:n_dead]] = True
    stuck[order[n_dead : n_dead + n_stuck]] = True
    levels = math.floor(cfg.force_max / cfg.resolution + 1e-9)
    stuck_value = rng.integers(0, levels + 1, size=K) * cfg.resolution
    reading[:, dead] = 0.0
    reading[:, stuck] = stuck_value[stuck]
    return SensorReadings(time=times, source_frame=frames, force=reading.astype(np.float32), dead=dead, stuck=stuck)
