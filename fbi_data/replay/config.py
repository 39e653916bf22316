"""Replay's settings (:class:`ReplayConfig`, defaults in one place) and its bad-input error."""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from fbi_data.contact.config import ContactConfig, LinkContactConfig
from fbi_data.contact.sensor_model import SensorModelConfig
from fbi_data.vision.config import CameraConfig, VisionConfig

#: where episodes run (``fbi_data.replay.executors``): this host's processes, or Ray tasks
Executor = Literal["process", "ray"]
EXECUTORS: tuple[str, ...] = typing.get_args(Executor)
#: the object surface contact is measured against
ContactGeometry = Literal["collision", "visual"]
#: frames replayed per batch when ``ReplayConfig.batch_frames`` is None, per device kind: on CUDA the fastest
#: of a measured sweep (one H100, 2026-12-24: 1,024 frames 3,603 frames/s, 4,096 3,324, 8,192 3,285, 16,384
#: 3,015, one episode 2,383; docs/benchmarks.md); on the CPU, where a launch runs on one thread and batching
#: saves only the per-launch and per-episode overheads, a few episodes, so that ``workers`` processes still
#: share a run
BATCH_FRAMES = {"cpu": 500, "cuda": 1024}


class ReplayError(ValueError):
    """Bad input found before any work; the message names file, episode and field."""


@dataclass
class ReplayConfig:
    """Settings of one replay: each default here, once (``fbi-data replay`` derives its options from the
    fields; ``--config`` reads a JSON object of them)."""

    traj: Path
    """The ``fbi-rl`` trajectory file (.h5) to replay."""
    out: Path
    """The Zarr store (a directory) to write."""
    hand: str | None = None
    """Registry hand name or MJCF / URDF path overriding the file's ``hand`` attribute (None: the file's)."""
    layout: str | None = None
    """Keypoint layout name or JSON file (None: the hand's dense layout, shadow_456 for the Shadow)."""
    sensor_layout: str | None = None
    """Real-sensor layout name or file (None: the hand's, shadow_sensor_148 for the Shadow; "", or 'none' on
    the command line: no sensor readings)."""
    cameras: list[CameraConfig] = field(default_factory=lambda: [CameraConfig()])
    """Depth cameras (default: one Azure-Kinect-like camera). A camera without a pose or position / look_at is
    aimed at the hand and the object of the file (fbi_data.replay.aim; the Shadow keeps its scene's view),
    and the store records where."""
    vision: VisionConfig = field(default_factory=VisionConfig)
    """The point-cloud stage."""
    contact: ContactConfig = field(default_factory=ContactConfig)
    """The dense barrier contact at every keypoint."""
    link_contact: LinkContactConfig = field(default_factory=LinkContactConfig)
    """The sparse link-wise reading."""
    sensor: SensorModelConfig = field(default_factory=SensorModelConfig)
    """The real-sensor model applied to the sensor layout's forces."""
    device: str = "cpu"
    """Warp / torch device of kinematics, contact and ray casts: cpu, cuda or cuda:N."""
    workers: int = 1
    """Episodes replayed in parallel processes of this host (executor process; the store is the same as with one)."""
    readers: int | None = None
    """Processes that validate the file and read the next batches' episodes ahead of a replay in this process
    (0: read inline; None: fbi_data.replay.reading.DEFAULT_READERS for a file of 32 episodes or more, 0
    with workers, which read their own). The store is the same whatever the value."""
    executor: Executor = "process"
    """Where episodes run: 'process' (this host: this process, or ``workers`` processes) or 'ray' (Ray tasks,
    one CPU each, one GPU each on cuda; pip install 'fbi-toolkit[ray]').

    The driver writes the store either way: the same store, the same ``resume``."""
    ray_address: str | None = None
    """Ray cluster to join (host:port of its head, or 'auto'; None: a new local Ray, or the one this process
    joined)."""
    resume: bool = False
    """Continue an interrupted replay into the same store."""
    append: bool = False
    """Add this file's episodes to the end of an existing store made with the same settings (corrective data:
    ``pipelines/dagger.py``); its episodes already in the store are skipped, so a rerun continues a cut-off one."""
    overwrite: bool = False
    """Delete an existing store (one this toolkit wrote) and start again."""
    zarr_format: Literal[2, 3] = 2
    """Zarr format of the store (2: readable by zarr 2.x readers)."""
    progress: bool = True
    """A progress bar on stderr (--quiet: none)."""
    contact_geometry: ContactGeometry = "collision"
    """Object surface contact is measured against: its convex collision parts, as MuJoCo simulated them, or
    the visual mesh.

    Envpool's shipped parts enclose their visual meshes by a median 0.4 to 3 mm, so on the visual mesh the
    hand would hover out of reach of the barrier while the physics has it pressing; the camera always sees
    the visual mesh. With ``model_xml`` both come from that model's body ``object`` (its collision geoms,
    its drawn geoms) and the episodes' object names are labels."""
    write_frames: int = 1000
    """Write finished episodes in groups of at least this many frames (1: every episode at once); a killed
    run loses at most one group's work.

    One write per array for the group: a chunk two episodes share is compressed once. A run killed between
    writes never loses the store's consistency."""
    batch_frames: int | None = None
    """Replay consecutive episodes of one object together, up to this many frames per batch; the store is the
    same whatever the value (None: fbi_data.replay.config.BATCH_FRAMES of the device kind; 1: one episode at
    a time).

    One launch of each stage for the batch; an episode longer than this is a batch alone."""

    def __post_init__(self):
        self.traj, self.out = Path(self.traj), Path(self.out)
        if self.contact_geometry not in typing.get_args(ContactGeometry):
            raise ValueError(f"ReplayConfig.contact_geometry must be 'collision' or 'visual', got {self.contact_geometry!r}")
        if self.workers < 1:
            raise ValueError(f"ReplayConfig.workers must be >= 1, got {self.workers}")
        if self.readers is not None and self.readers < 0:
            raise ValueError(f"ReplayConfig.readers must be >= 0, got {self.readers}")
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
        if self.resume + self.append + self.overwrite > 1:
            raise ValueError("ReplayConfig: resume, append and overwrite exclude each other")

    @classmethod
    def from_store_attrs(cls, attrs: dict, traj: Path, out: Path, **fields) -> ReplayConfig:
        """The settings a store was replayed with (its root attributes), for ``traj`` into ``out``;
        ``fields`` override (device, append, progress...): what makes more frames exactly like the store's."""
        from fbi_data.config import load_config

        return cls(traj=Path(traj), out=Path(out), layout=attrs["layout_name"],
                   sensor_layout=attrs.get("sensor_layout_name") or "",
                   cameras=[CameraConfig.from_dict(c, "store attribute 'cameras'") for c in attrs["cameras"]],
                   vision=load_config(VisionConfig, attrs["vision"]),
                   contact=load_config(ContactConfig, attrs["contact"]),
                   link_contact=load_config(LinkContactConfig, attrs.get("link_contact", {})),
                   sensor=load_config(SensorModelConfig, attrs.get("sensor_model", {})),
                   contact_geometry=attrs.get("contact_geometry", "collision"), **fields)

    @property
    def frames_per_batch(self) -> int:
        """``batch_frames``, or the device's default (:data:`BATCH_FRAMES`)."""
        if self.batch_frames is not None:
            return self.batch_frames
        return BATCH_FRAMES["cuda" if self.device.startswith("cuda") else "cpu"]
