"""Reading the torch files of a run (``model.pt``, ``checkpoint.pt``, PPO's ``agent.pt`` / ``train_state.pt``).

Every read is ``torch.load(weights_only=True)``: tensors and plain containers only, so a file from elsewhere
that pickles an object is refused, not run (docs/security.md). A file cut off by a full disk, or one that is
no checkpoint at all, is one line naming the file.
"""

from __future__ import annotations

from pathlib import Path

import torch


def load_weights(path: str | Path, keys: tuple[str, ...] = (), map_location: str | torch.device = "cpu") -> dict:
    """The dict saved in ``path``; ValueError naming the file when it cannot be read, is no dict, or lacks one
    of ``keys``. FileNotFoundError passes through."""
    path = Path(path)
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # noqa: BLE001 - a cut-off zip, a pickle of objects, bytes of something else
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ValueError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {first[:200]})") from None
    if not isinstance(obj, dict) or any(k not in obj for k in keys):
        want = f"a dict with {', '.join(keys)}" if keys else "a dict of tensors"
        raise ValueError(f"{path}: not a checkpoint of this toolkit (expected {want}, got {type(obj).__name__})")
    return obj


def load_state(module: torch.nn.Module, state: dict, path: str | Path, what: str = "weights") -> None:
    """``module.load_state_dict(state)``, or ValueError naming ``path`` when the tensors do not fit the module
    (another model's file, or another size of it)."""
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{path}: its {what} do not fit this run's model ({first[:200]})") from None
