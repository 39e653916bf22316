"""Configurations of the dense-contact engine and of the link-wise reading (defaults in one place; units in
the field docs). Plain dataclasses, no Warp: the command line derives its options from them."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ContactConfig:
    """Parameters of :func:`fbi_data.contact.compute`; see ``docs/contact-model.md`` for the formulas.

    The defaults give ``F(0) ~ 0.31 N``, ``F(-0.5 mm) ~ 1.0 N`` and ``F(-1 mm) ~ 1.8 N`` for a
    taxel of ``default_area``, and the 0.1 N binary threshold is crossed at a gap of about 0.17 mm.
    """

    d_hat: float = 1.0e-3
    """Barrier activation distance (m): no force at or beyond it."""
    d_ext: float = 1.0e-4
    """Distance (m) below which the barrier force is continued linearly (C1), finite for d <= 0."""
    kappa: float = 3.0e11
    """Barrier stiffness (N/m^5): force = kappa * area * (-db/dd), db/dd in m^3."""
    default_area: float = 2.5e-5
    """Taxel area (m^2) when ``kp_area`` is not given (5 mm x 5 mm)."""
    query_margin: float = 1.0e-3
    """Extra query distance (m) beyond ``d_hat``: keypoints within ``d_hat + query_margin`` get a
    distance, closest point, normal and slip; farther ones (and ones deeper inside than that) are culled."""
    max_angle: float = math.radians(75.0)
    """Angular gate (rad): a keypoint senses only if the angle between its outward normal and the
    direction towards the object (minus the contact normal) is at most this."""
    angular_weighting: bool = True
    """Scale the force by cos(angle) inside the gate (normal component on the taxel)."""
    binary_threshold: float = 0.1
    """Binary contact where force > this (N)."""
    taxel_footprint: bool = True
    """Each keypoint reads the object's nearest approach over its taxel, a disc of its area around it in its
    tangent plane (centre and two rings of samples), not only at its centre: an object's corner or edge
    pressing between keypoints (a point contact, as MuJoCo's are) registers on the taxels it lies in
    (``docs/contact-model.md``, "Taxel footprint"). False: the keypoint reads at its centre alone."""
    batch_frames: int = 2048
    """Frames per kernel launch; bounds device memory to about 110 bytes * batch_frames * K."""
    contact_capacity: int | None = None
    """Capacity of the per-batch compact list of (frame, keypoint) binary contacts; overflow is flagged.
    None: frames per batch x keypoints, which cannot overflow (8 bytes per keypoint and frame)."""
    sign_method: str = "pseudonormal"
    """Inside test: "pseudonormal" (angle-weighted pseudonormal of the closest feature; exact for closed,
    outward-wound meshes, cheapest) or "winding" (Warp's fast winding number; robust to holes, ~4x slower on CPU)."""
    winding_accuracy: float = 2.0
    """Accuracy of Warp's fast winding number (dipole approximation); Warp's default."""

    def __post_init__(self) -> None:
        positive = ("d_hat", "d_ext", "kappa", "default_area", "binary_threshold", "winding_accuracy")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"ContactConfig.{name} must be a finite number > 0, got {value!r}")
        if self.d_ext >= self.d_hat:
            raise ValueError(f"ContactConfig.d_ext ({self.d_ext}) must be smaller than d_hat ({self.d_hat})")
        if not (math.isfinite(self.query_margin) and self.query_margin >= 0):
            raise ValueError(f"ContactConfig.query_margin must be >= 0, got {self.query_margin!r}")
        if not (0.0 < self.max_angle <= math.pi):
            raise ValueError(f"ContactConfig.max_angle must be in (0, pi] rad, got {self.max_angle!r}")
        if self.sign_method not in ("pseudonormal", "winding"):
            raise ValueError(f"ContactConfig.sign_method must be 'pseudonormal' or 'winding', got {self.sign_method!r}")
        for name in ("batch_frames", "contact_capacity"):
            value = getattr(self, name)
            if name == "contact_capacity" and value is None:
                continue
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"ContactConfig.{name} must be an int >= 1, got {value!r}")

    @property
    def query_distance(self) -> float:
        """Largest distance (m) a keypoint is queried at: ``d_hat + query_margin``."""
        return self.d_hat + self.query_margin


@dataclass(frozen=True)
class LinkContactConfig:
    """The sparse link-wise reading: which links touch an object (``fbi_data.contact.link_contact``)."""

    tolerance: float = 5.0e-6
    """A link touches when its collision shape is within this of an object (m)."""
    sphere_spacing: float = 0.5e-3
    """Spacing of the spheres along capsule and cylinder axes (m)."""
    box_spacing: float = 2.0e-3
    """Spacing of the points on box faces (m)."""
    max_depth: float = 5.0e-3
    """Deepest penetration of a link sphere into an object that the BVH query sees (m); replayed MuJoCo
    states penetrate by up to a few millimetres."""

    def __post_init__(self):
        if not self.tolerance >= 0:
            raise ValueError(f"LinkContactConfig.tolerance must be >= 0 m, got {self.tolerance}")
        for name in ("sphere_spacing", "box_spacing", "max_depth"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LinkContactConfig.{name} must be > 0 m, got {getattr(self, name)}")
