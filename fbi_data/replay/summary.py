"""What a replay reports: the running tally shown on its progress bar, and the summary it returns."""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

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

    def format(self) -> str:
        fps = self.frames / self.seconds if self.seconds > 0 else float("nan")
        lines = [
            f"wrote {self.out}: {self.episodes} episodes, {self.frames} frames in {self.seconds:.1f} s "
            f"({fps:.1f} frames/s, peak memory {self.peak_rss_mb:.0f} MB)"
            + (f"; {self.skipped} episodes already complete (resumed)" if self.skipped else ""),
            "  contact rate per link group (fraction of frames with any keypoint in contact):",
        ]
        lines += [f"    {k:<10} {100 * v:5.1f} %" for k, v in self.contact_rate.items()]
        return "\n".join(lines)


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
        self.bar = tqdm(total=episodes, desc="replay", unit="ep", disable=not enabled)

    def add(self, arrays: dict) -> None:
        """Count one finished episode."""
        self.frames += len(arrays["state"])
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
        )
