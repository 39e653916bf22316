"""``replay``: an ``fbi-rl`` trajectory file -> a DP3-compatible Zarr dataset.

A run is the sequence of its stages, each in its own module:

1. read and validate the trajectory, plan the run  (``plan.py``, ``fbi_data.trajectory``)
2. forward kinematics of links and keypoints  (``episode.py``, ``fbi_data.kinematics``)
3. dense contact + sparse link-wise + sensor-model readings  (``fbi_data.contact``)
4. partial point clouds seen by the camera(s)  (``fbi_data.vision``)
5. ground-truth point flow  (``fbi_data.vision``, from the same ray hits)
6. the goal point cloud  (``fbi_data.vision``)
7. robot state and actions  (from the file)

and finished episodes are written to the store in groups (``run.py``, ``fbi_data.dataset``), where
the executor runs them (``executors.py``: this process, a process pool, Ray), with progress and a
summary (``summary.py``). Settings: :class:`ReplayConfig` (``config.py``), which imports lightly
(the command line derives its options from it); the stages load on first use.
"""

from fbi_data.lazy import lazy_exports
from fbi_data.replay.config import BATCH_FRAMES, EXECUTORS, ReplayConfig, ReplayError

__getattr__, __dir__ = lazy_exports(__name__, {
    "TABLE_HALF_THICKNESS": "fbi_data.replay.episode",
    "EpisodeReplayer": "fbi_data.replay.episode",
    "replay_items": "fbi_data.replay.episode",
    "ReplayPlan": "fbi_data.replay.plan",
    "check_device": "fbi_data.replay.plan",
    "make_plan": "fbi_data.replay.plan",
    "plan": "fbi_data.replay.plan",
    "replay": "fbi_data.replay.run",
    "ReplaySummary": "fbi_data.replay.summary",
})

__all__ = [
    "BATCH_FRAMES",
    "EXECUTORS",
    "TABLE_HALF_THICKNESS",
    "EpisodeReplayer",
    "ReplayConfig",
    "ReplayError",
    "ReplayPlan",
    "ReplaySummary",
    "check_device",
    "make_plan",
    "plan",
    "replay",
    "replay_items",
]
