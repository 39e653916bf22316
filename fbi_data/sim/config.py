"""Settings of the scripted trajectory generator (no heavy imports: the CLI reads its defaults)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class RolloutConfig:
    """Settings of ``fbi-data rollout`` (defaults in one place).

    control_hz: policy rate (Hz); each control step runs ``1 / (control_hz * timestep)`` physics steps.
    base_flex: base pose as a fraction of each actuator's range (0 = lower end).
    amplitude: oscillation amplitude as a fraction of each actuator's range.
    freq_range: range of oscillation frequencies (Hz).
    settle_s: simulated time before recording, so the object rests in the palm.
    """

    hand: str = "shadow"
    object: str = "cube"
    object_scale: float = 1.0
    episodes: int = 4
    steps: int = 100
    seed: int = 0
    control_hz: float = 25.0
    timestep: float = 0.002
    base_flex: float = 0.45
    amplitude: float = 0.45
    freq_range: tuple[float, float] = (0.2, 1.2)
    settle_s: float = 0.4
    table: bool = True

    def __post_init__(self):
        for name in ("episodes", "steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"RolloutConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.control_hz <= 0:
            raise ValueError(f"RolloutConfig.control_hz must be positive, got {self.control_hz}")
        substeps = 1.0 / (self.control_hz * self.timestep)
        if abs(substeps - round(substeps)) > 1e-6:
            raise ValueError(
                f"RolloutConfig: 1/(control_hz*timestep) = {substeps:.4g} must be an integer number of physics steps"
            )
        if not 0 <= self.amplitude <= 0.5:
            raise ValueError(f"RolloutConfig.amplitude must be in [0, 0.5], got {self.amplitude}")

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.control_hz * self.timestep)))
