"""Named stages that run once: a finished stage's record is its complete output (the table, DAgger)."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


class StageError(RuntimeError):
    """A stage failed; the message names it."""


def _write_json(path: Path, doc: Any) -> None:
    """Write ``doc`` so that a reader sees the whole file or none (tmp + rename)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path)


class Stages:
    """Runs named stages once: a finished stage's record ``stages/NAME.json`` is its complete output."""

    def __init__(self, work: Path):
        self.dir = work / "stages"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.times: dict[str, float] = {}

    def _path(self, name: str) -> Path:
        return self.dir / (name.replace(" ", "_").replace("/", "-") + ".json")

    def run(self, name: str, fn: Callable[..., Any], *args: Any, inputs: dict[str, Any] | None = None) -> Any:
        """``fn(*args)`` unless the stage finished before; returns its (recorded) result.

        ``inputs``: the settings the stage's result depends on (JSON values), kept in its record. A finished
        stage whose record holds other inputs refuses (:class:`StageError` naming the record and the first
        differing setting) instead of serving a result made otherwise; a record made without inputs is used
        unchecked."""
        path = self._path(name)
        inputs = None if inputs is None else json.loads(json.dumps(inputs))
        if path.exists():
            rec = json.loads(path.read_text())
            _check_inputs(path, name, rec.get("inputs"), inputs)
            self.times[name] = rec["wall_s"]
            print(f"[{name}] done before ({rec['wall_s']:.1f} s): skipped", flush=True)
            return rec["result"]
        print(f"\n[{name}]", flush=True)
        t0 = time.time()
        try:
            result = fn(*args)
        except Exception as exc:
            raise StageError(f"stage '{name}' failed: {type(exc).__name__}: {exc}") from exc
        wall = time.time() - t0
        _write_json(path, {"stage": name, "wall_s": wall, "inputs": inputs, "result": result})
        self.times[name] = wall
        print(f"[{name}] {wall:.1f} s", flush=True)
        return result


def _check_inputs(path: Path, name: str, recorded: dict | None, inputs: dict | None) -> None:
    """Refuse a finished stage whose recorded inputs differ from ``inputs`` (both given)."""
    if recorded is None or inputs is None:
        return
    def show(d: dict, key: str) -> str:
        return json.dumps(d[key]) if key in d else "(not set)"

    for key in sorted(recorded.keys() | inputs.keys()):
        if key not in recorded or key not in inputs or recorded[key] != inputs[key]:
            raise StageError(f"{path}: stage '{name}' was run with {key}={show(recorded, key)}, this run asks "
                             f"{key}={show(inputs, key)}: use another work folder (nothing was changed)")
