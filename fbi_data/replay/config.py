"""Replay's settings (:class:`ReplayConfig`, defaults in one place) and its bad-input error."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from fbi_data.contact import ContactConfig
from fbi_data.contact.link_contact import LinkContactConfig
from fbi_data.contact.sensor_model import SensorModelConfig
from fbi_data.replay.executors import EXECUTORS
from fbi_data.vision import CameraConfig, VisionConfig

#: frames replayed per batch when ``ReplayConfig.batch_frames`` is None, per device kind: on CUDA enough
#: to fill the GPU's threads; on the CPU, where a launch runs on one thread and batching saves only the
#: per-launch and per-episode overheads, a few episodes, so that ``workers`` processes still share a run
BATCH_FRAMES = {"cpu": 500, "cuda": 8192}


class ReplayError(ValueError):
    """Bad input found before any work; the message names file, episode and field."""


@dataclass
class ReplayConfig:
    """Settings of one replay (defaults in one place; the CLI mirrors them).

    traj: the ``fbi-rl`` file. out: the Zarr store to write.
    hand: registry name or MJCF path overriding the file's ``hand``.
    layout / sensor_layout: layout names or files (None: the hand's defaults; ``sensor_layout=""`` disables it).
    cameras: depth cameras (default: one Azure-Kinect-like camera looking at the palm).
    device: Warp/torch device for FK, contact and ray casts (``cpu`` or ``cuda``).
    workers: episodes replayed in parallel processes of this host (the store is the same as with one).
    executor: where episodes run: ``process`` (this host: this process, or ``workers`` processes) or
        ``ray`` (Ray tasks on the cluster at ``ray_address``; None: a new local Ray, or the one this
        process joined). The driver writes the store either way: the same store, the same ``resume``.
    contact_geometry: the object surface contact is measured against. ``"collision"`` (default): its
        convex collision parts, the surface MuJoCo simulated (envpool's shipped parts enclose their
        visual meshes by a median 0.4 to 3 mm, so on the visual mesh the hand would hover out of
        reach of the barrier while the physics has it pressing). ``"visual"``: the visual mesh (the
        camera always sees the visual mesh). With ``model_xml`` both come from that model's body
        ``object`` (its collision geoms, its drawn geoms) and the episodes' object names are labels.
    """

    traj: Path
    out: Path
    hand: str | None = None
    layout: str | None = None
    sensor_layout: str | None = None
    cameras: list[CameraConfig] = field(default_factory=lambda: [CameraConfig()])
    vision: VisionConfig = field(default_factory=VisionConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    link_contact: LinkContactConfig = field(default_factory=LinkContactConfig)
    sensor: SensorModelConfig = field(default_factory=SensorModelConfig)
    device: str = "cpu"
    workers: int = 1
    executor: str = "process"
    ray_address: str | None = None
    resume: bool = False
    overwrite: bool = False
    zarr_format: int = 2
    progress: bool = True
    contact_geometry: str = "collision"
    write_frames: int = 1000
    """Finished episodes are written to the store in groups of at least this many frames (one write
    per array for the group: a chunk two episodes share is compressed once). A run killed between
    writes loses at most that much work, never the store's consistency; 1 writes every episode."""
    batch_frames: int | None = None
    """Consecutive episodes of the same object are replayed together, up to this many frames per batch
    (one launch of each stage for the batch; an episode longer than this is a batch alone): the store is
    the same whatever the value. None: :data:`BATCH_FRAMES` for the device; 1: one episode at a time."""

    def __post_init__(self):
        self.traj, self.out = Path(self.traj), Path(self.out)
        if self.contact_geometry not in ("collision", "visual"):
            raise ValueError(f"ReplayConfig.contact_geometry must be 'collision' or 'visual', got {self.contact_geometry!r}")
        if self.workers < 1:
            raise ValueError(f"ReplayConfig.workers must be >= 1, got {self.workers}")
        if self.executor not in EXECUTORS:
            raise ValueError(f"ReplayConfig.executor must be one of {list(EXECUTORS)}, got {self.executor!r}")
        if self.executor == "ray" and self.workers != 1:
            raise ValueError("ReplayConfig.workers is for the process executor: Ray runs as many episodes at once "
                             "as the cluster has CPUs (GPUs with device cuda)")
        if self.ray_address is not None and self.executor != "ray":
            raise ValueError("ReplayConfig.ray_address needs executor 'ray'")
        if self.write_frames < 1:
            raise ValueError(f"ReplayConfig.write_frames must be >= 1, got {self.write_frames}")
        if self.batch_frames is not None and self.batch_frames < 1:
            raise ValueError(f"ReplayConfig.batch_frames must be >= 1, got {self.batch_frames}")
        if self.zarr_format not in (2, 3):
            raise ValueError(f"ReplayConfig.zarr_format must be 2 or 3, got {self.zarr_format}")
        if self.resume and self.overwrite:
            raise ValueError("ReplayConfig: resume and overwrite exclude each other")

    @property
    def frames_per_batch(self) -> int:
        """``batch_frames``, or the device's default (:data:`BATCH_FRAMES`)."""
        if self.batch_frames is not None:
            return self.batch_frames
        return BATCH_FRAMES["cuda" if self.device.startswith("cuda") else "cpu"]
