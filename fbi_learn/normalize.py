"""Min/max normaliser to [-1, 1], fitted on the training split and saved as JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

_EPS = 1e-6


class MinMaxNormalizer:
    """Per-channel (last axis) affine map ``x -> (x - lo) * 2 / (hi - lo) - 1``.

    Channels whose range is below 1e-6 are only shifted (scale 1), so constant
    inputs map to 0 instead of blowing up.
    """

    def __init__(self, stats: dict[str, tuple[list[float], list[float]]] | None = None):
        self.stats: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for k, (lo, hi) in (stats or {}).items():
            self.stats[k] = (np.asarray(lo, np.float32), np.asarray(hi, np.float32))
        self._cache: dict[tuple[str, str], tuple[torch.Tensor, torch.Tensor]] = {}

    def fit(self, key: str, x: np.ndarray) -> None:
        """Fit channel ranges of ``x (..., C)`` for ``key``."""
        flat = np.asarray(x, np.float32).reshape(-1, x.shape[-1])
        self.stats[key] = (flat.min(0), flat.max(0))
        self._cache.clear()

    def __contains__(self, key: str) -> bool:
        return key in self.stats

    def _scale_offset(self, key: str, device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
        ck = (key, str(device))
        if ck not in self._cache:
            if key not in self.stats:
                raise KeyError(f"normaliser has no statistics for '{key}'")
            lo, hi = self.stats[key]
            rng = hi - lo
            scale = np.where(rng > _EPS, 2.0 / np.maximum(rng, _EPS), 1.0).astype(np.float32)
            offset = np.where(rng > _EPS, -1.0 - lo * scale, -lo).astype(np.float32)
            self._cache[ck] = (torch.from_numpy(scale).to(device), torch.from_numpy(offset).to(device))
        return self._cache[ck]

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        s, o = self._scale_offset(key, x.device)
        return x * s + o

    def unnormalize(self, key: str, y: torch.Tensor) -> torch.Tensor:
        s, o = self._scale_offset(key, y.device)
        return (y - o) / s

    def scale(self, key: str, device: torch.device | str = "cpu") -> torch.Tensor:
        """Per-channel multiplier (1 / unit of the normalised space)."""
        return self._scale_offset(key, device)[0]

    def to_dict(self) -> dict[str, dict[str, list[float]]]:
        return {k: {"min": lo.tolist(), "max": hi.tolist()} for k, (lo, hi) in self.stats.items()}

    @classmethod
    def from_dict(cls, d: dict[str, dict[str, list[float]]]) -> MinMaxNormalizer:
        return cls({k: (v["min"], v["max"]) for k, v in d.items()})

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> MinMaxNormalizer:
        return cls.from_dict(json.loads(Path(path).read_text()))
