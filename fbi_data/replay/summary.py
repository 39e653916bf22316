"""What a replay reports: the running tally shown on its progress bar, and the summary it returns."""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fbi_data.dataset.verify import MIN_OBJECT_SEEN
from fbi_data.replay.plan import ReplayPlan


@dataclass
class ReplaySummary:
    out: Path
    episodes: int
    skipped: int
    frames: int
    seconds: float
    contact_rate: dict[str, float]
    peak_rss_mb: float
    object_seen: float = float("nan")
    """Fraction of the frames whose point cloud has a point on the object."""
    cameras: list = field(default_factory=list)
    """The cameras the clouds were rendered with (aimed where none was given a pose)."""

    def format(self) -> str:
        if self.frames == 0:  # a resumed store that was complete: no table of zeros
            return f"{self.out}: all {self.skipped} episodes already complete; nothing to replay"
        fps = self.frames / self.seconds if self.seconds > 0 else float("nan")
        lines = [
            f"wrote {self.out}: {self.episodes} episodes, {self.frames} frames in {self.seconds:.1f} s "
            f"({fps:.1f} frames/s, peak memory {self.peak_rss_mb:.0f} MB)"
            + (f"; {self.skipped} episodes already complete (resumed)" if self.skipped else ""),
            "  contact rate per link group (fraction of frames with any keypoint in contact):",
        ]
        lines += [f"    {k:<10} {100 * v:5.1f} %" for k, v in self.contact_rate.items()]
        lines.append(f"  point clouds see the object in {100 * self.object_seen:.1f} % of frames")
        if self.object_seen < MIN_OBJECT_SEEN:
            lines.append(self.unseen_warning())
        return "\n".join(lines)

    def unseen_warning(self) -> str:
        """The loud line for clouds that miss the object, with the fix."""
        where = "; ".join(f"position {[round(float(x), 3) for x in c.centre]} look_at {[round(float(x), 3) for x in c.target]}"
                          for c in self.cameras)
        return (f"WARNING: the camera sees the object in only {100 * self.object_seen:.1f} % of frames "
                f"({where}): aim it with --camera '{{\"position\": [x, y, z], \"look_at\": [x, y, z]}}' "
                "(m, world) at the hand, or leave position and look_at out to let replay aim it")


def object_seen(points: np.ndarray, segment: np.ndarray) -> np.ndarray:
    """(T,) bool: frame t's cloud has a point on the object (segment 0; an empty cloud is all zeros,
    its segments 0 too)."""
    return np.any(segment == 0, axis=1) & np.any(points != 0, axis=(1, 2))


class ReplayProgress:
    """Frames done and the frames in contact per link group of the hand, with a tqdm bar (episodes)."""

    def __init__(self, p: ReplayPlan, episodes: int, t0: float, enabled: bool = True):
        """``t0``: ``time.perf_counter()`` when the replay started (frames/s count from there)."""
        from tqdm import tqdm

        self.t0 = t0
        self.frames = 0
        groups = [p.hand.link_groups[n] for n in p.layout.link_names]
        # keypoint columns of each link group
        self.group_keypoints = {g: np.isin(p.layout.kp_link, [i for i, gg in enumerate(groups) if gg == g])
                                for g in dict.fromkeys(groups)}
        self.contact_frames = {g: 0 for g in self.group_keypoints}
        self.seen_frames = 0
        self.cameras = p.aimed_cameras
        self.bar = tqdm(total=episodes, desc="replay", unit="ep", disable=not enabled)

    def add(self, arrays: dict) -> None:
        """Count one finished episode."""
        self.frames += len(arrays["state"])
        self.seen_frames += int(object_seen(arrays["point_cloud"], arrays["point_segment"]).sum())
        tact = arrays["tactile"]
        for g, kp_cols in self.group_keypoints.items():
            self.contact_frames[g] += int(np.sum(tact[:, kp_cols].any(axis=1)))
        self.bar.update(1)
        self.bar.set_postfix(frames=self.frames, fps=f"{self.frames / (time.perf_counter() - self.t0):.1f}")

    def close(self) -> None:
        self.bar.close()

    def summary(self, out: Path, episodes: int, skipped: int, workers: int) -> ReplaySummary:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        if workers > 1:  # the pool's workers (Ray's run outside this process tree)
            peak += resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        frames = self.frames
        return ReplaySummary(
            out=out,
            episodes=episodes,
            skipped=skipped,
            frames=frames,
            seconds=time.perf_counter() - self.t0,
            contact_rate={g: (n / frames if frames else 0.0) for g, n in self.contact_frames.items()},
            peak_rss_mb=peak,
            object_seen=self.seen_frames / frames if frames else float("nan"),
            cameras=self.cameras,
        )
