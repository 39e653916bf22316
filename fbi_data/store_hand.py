"""The hand and the keypoint layout a replay store was made with, for the pictures and the viewer.

A store records them itself (root attributes, ``docs/dataset-format.md``): ``layout`` (the layout file's
JSON, so a user's layout travels with the store), ``hand_identity`` (``Hand.identity``: the registry name,
or the hand file's ``sha256:<hex>``) and ``hand_model`` (the MJCF of a MuJoCo hand and its root body).
:func:`store_hand` gives them back, trying in turn: the layout stored in the store, else the layout file
named ``layout_name`` here when its hash is the store's; the hand by its registry name, else its file
when that file is here with the same content, else the stored MJCF. Older stores (before these
attributes) resolve by names alone. What cannot be found is said in ``notes``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class StoreHand:
    """hand: a ``Hand`` or None; layout: the store's ``Layout`` or None; notes: why one is missing."""

    hand: object | None = None
    layout: object | None = None
    notes: list[str] = field(default_factory=list)


def store_hand(attrs: dict, source_dir: str | Path | None = None) -> StoreHand:
    """The hand and layout of a store from its root ``attrs`` (see module docstring); ``source_dir``:
    the folder of the store's source trajectory, where a hand file named relative to it may be."""
    out = StoreHand()
    out.layout = _layout(attrs, out.notes)
    out.hand = _hand(attrs, source_dir, out.notes)
    return out


def _layout(attrs: dict, notes: list[str]):
    from fbi_data.layouts.format import layout_from_json, load_layout

    if isinstance(attrs.get("layout"), dict):
        layout = layout_from_json(attrs["layout"], "store attribute 'layout'")
        if layout.hash == attrs.get("layout_hash"):
            return layout
        notes.append("the store's layout does not match its layout_hash: looking for the layout by name")
    try:
        layout = load_layout(attrs["layout_name"])
    except (FileNotFoundError, KeyError, ValueError) as exc:
        notes.append(f"layout {attrs.get('layout_name')!r} not stored and not available here ({exc}): "
                     "no hand mesh, no per-link map")
        return None
    if layout.hash != attrs.get("layout_hash"):
        notes.append(f"layout {layout.name!r} here differs from the store's (hash): no hand mesh, no per-link map")
        return None
    return layout


def _hand(attrs: dict, source_dir, notes: list[str]):
    from fbi_data.hands import MjcfHand, get_hand
    from fbi_data.mjmodel.files import resolve_model_xml

    name = str(attrs.get("hand"))
    identity = attrs.get("hand_identity")
    candidates = [name] + ([str(Path(source_dir) / name)] if source_dir is not None else [])
    for candidate in candidates:
        try:
            hand = get_hand(candidate)
        except (KeyError, FileNotFoundError, ValueError):
            continue
        if identity is None or hand.identity == identity:
            return hand
        notes.append(f"hand file {candidate!r} has changed since the replay: drawing the stored model")
        break
    model = attrs.get("hand_model")
    if isinstance(model, dict) and model.get("mjcf"):
        try:
            xml, assets = resolve_model_xml(model["mjcf"])  # meshes at their recorded paths, or installed ones
            hand = MjcfHand(name=name, mjcf=xml, root_body=model["root_body"], assets=assets)
            hand.model  # noqa: B018 (compiled here: an error belongs in the notes)
            return hand
        except ValueError as exc:
            notes.append(f"the stored hand model does not compile here ({exc}): no hand mesh")
            return None
    notes.append(f"hand {name!r} not available here: no hand mesh")
    return None


def hand_attrs(hand, layout) -> dict:
    """The root attributes that let :func:`store_hand` find ``hand`` and ``layout`` again."""
    model = {"mjcf": hand.mjcf, "root_body": hand.root_body} if hand.mjcf is not None else None
    return {"layout": layout.to_json(), "hand_identity": hand.identity, "hand_model": model}
