"""Settings of the scripted trajectory generator (no heavy imports: the CLI reads its defaults)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class RolloutConfig:
    """Settings of ``fbi-data rollout`` (defaults in one place; the CLI's options come from these fields)."""

    hand: str = "shadow"
    """Hand registry name or MJCF / URDF file."""
    object: str = "cube"
    """Object name or mesh path."""
    object_scale: float = 1.0
    """Uniform object scale."""
    episodes: int = 4
    """Number of episodes."""
    steps: int = 100
    """Frames per episode."""
    seed: int = 0
    """Random seed (a run is deterministic for it)."""
    control_hz: float = 25.0
    """Policy rate (Hz); each control step runs 1 / (control_hz * timestep) physics steps."""
    timestep: float = 0.002
    """Physics step (s)."""
    base_flex: float = 0.45
    """Base pose as a fraction of each actuator's range (0 = lower end)."""
    amplitude: float = 0.45
    """Oscillation amplitude as a fraction of each actuator's range."""
    freq_range: tuple[float, float] = (0.2, 1.2)
    """Range of oscillation frequencies (Hz)."""
    settle_s: float = 0.4
    """Simulated time before recording, so the object rests in the palm (s)."""
    table: bool = True
    """A ground plane under the hand (--no-table: none)."""
    palm_normal: tuple[float, float, float] | None = None
    """World direction out of the palm at the hand's open pose (x,y,z), for a hand whose geometry does not
    give it; None: from the geometry (``fbi_data.hands.geometry.palm_frame``)."""

    def __post_init__(self):
        for name in ("episodes", "steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"RolloutConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.control_hz <= 0:
            raise ValueError(f"RolloutConfig.control_hz must be positive, got {self.control_hz}")
        substeps = 1.0 / (self.control_hz * self.timestep)
        if abs(substeps - round(substeps)) > 1e-6:
            raise ValueError(
                f"RolloutConfig.control_hz: 1/(control_hz*timestep) = {substeps:.4g} must be an integer number of physics steps"
            )
        if self.palm_normal is not None:
            self.palm_normal = tuple(float(x) for x in self.palm_normal)
            if len(self.palm_normal) != 3 or not any(self.palm_normal):
                raise ValueError(f"RolloutConfig.palm_normal must be 3 numbers, not all zero, got {self.palm_normal}")
        if not 0 <= self.amplitude <= 0.5:
            raise ValueError(f"RolloutConfig.amplitude must be in [0, 0.5], got {self.amplitude}")

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.control_hz * self.timestep)))
