"""Sparse link-wise tactile layout: one reading per contact-capable link (the paper's ablation).

The contact-capable links of a MuJoCo hand are the bodies moved by a joint that carry
geometry, plus any other link the dense layout puts keypoints on (the Allegro palm, which is
the fixed root): on the Shadow Hand the 24 bodies of its 24 joints (wrist, palm, four
knuckles, little-finger metacarpal, 15 phalanges, thumb base and hub; the fixed forearm is
left out). A dense layout reduces onto
them by taking the maximum over each link's keypoints (binary contact: "any keypoint in
contact"); links without dense keypoints map to no keypoint (replay measures them from
link contact directly).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fbi_data.layouts.format import Layout


@dataclass
class SparseLayout:
    """link_names: (L,) links with one reading each; kp_to_link: (K,) index into link_names per dense keypoint."""

    hand: str
    dense: str
    link_names: list[str]
    kp_to_link: np.ndarray

    def reduce(self, kp_values: np.ndarray) -> np.ndarray:
        """(..., K) dense readings -> (..., L) per-link maximum (0 for links without keypoints)."""
        kp_values = np.asarray(kp_values)
        out = np.zeros(kp_values.shape[:-1] + (len(self.link_names),), dtype=kp_values.dtype)
        for li in range(len(self.link_names)):
            sel = self.kp_to_link == li
            if np.any(sel):
                out[..., li] = kp_values[..., sel].max(axis=-1)
        return out


def sparse_from_dense(dense: Layout, hand=None) -> SparseLayout:
    """The sparse link-wise layout of ``dense``'s hand, with the dense keypoints' link assignment."""
    from fbi_data.hands import get_hand

    hand = hand if hand is not None else get_hand(dense.hand)
    jointed = hand.contact_links
    unknown = [n for n in dense.link_names if n not in hand.link_names]
    if unknown:
        raise ValueError(f"{dense.name}: keypoint links {unknown} are not links of hand {dense.hand}")
    links = [n for n in hand.link_names if n in jointed or n in dense.link_names]
    idx = np.array([links.index(n) for n in dense.link_names], dtype=np.int64)
    return SparseLayout(dense.hand, dense.name, links, idx[dense.kp_link])
