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
summary (``summary.py``). Settings: :class:`ReplayConfig` (``config.py``).
"""

from fbi_data.replay.config import BATCH_FRAMES, ReplayConfig, ReplayError
from fbi_data.replay.episode import TABLE_HALF_THICKNESS, EpisodeReplayer, replay_items
from fbi_data.replay.plan import ReplayPlan, check_device, make_plan, plan
from fbi_data.replay.run import replay
from fbi_data.replay.summary import ReplaySummary

__all__ = [
    "BATCH_FRAMES",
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
