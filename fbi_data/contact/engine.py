"""Dense contact at every hand keypoint against posed object meshes: the public entry point.

``compute`` validates inputs, then runs a :class:`ContactEngine` over frames in batches of
``cfg.batch_frames``: each batch is one kernel launch over (frames, keypoints), with device
buffers allocated once for the batch size and reused for every batch. A replay keeps its engines
(one per object and layout) across calls: :meth:`ContactEngine.compute` grows the buffers only
when a larger batch comes.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
import warp as wp

from fbi_data.contact.config import ContactConfig
from fbi_data.contact.kernels import FOOTPRINT_RING, contact_kernel
from fbi_data.contact.meshes import ContactMeshes
from fbi_data.transforms import quat_to_matrix

#: samples on a footprint's two rings
FOOTPRINT_SAMPLES = 2 * FOOTPRINT_RING

#: the arrays of a :class:`ContactResult` that :meth:`ContactEngine.compute` can be asked for: the kernel's
#: outputs (:meth:`ContactEngine.reserve`), then the contact list
RESULT_FIELDS = ("distance", "closest_point", "contact_normal", "object_id", "face", "force", "slip_speed",
                 "binary", "link_binary", "link_force", "contacts")


@dataclass
class ContactResult:
    """Per-frame, per-keypoint contact readings (T frames, K keypoints, L links).

    Keypoints with no object surface within ``cfg.query_distance`` have ``object_id == -1``,
    ``distance == +inf``, zero closest point, normal, force and slip. An array that
    :meth:`ContactEngine.compute` was not asked for (its ``fields``) is None.
    """

    distance: np.ndarray | None
    """(T, K) float32 m: signed distance to the nearest object surface, negative inside."""
    closest_point: np.ndarray | None
    """(T, K, 3) float32 m: closest object surface point, world frame."""
    contact_normal: np.ndarray | None
    """(T, K, 3) float32: unit outward object normal at the closest point (from object towards an outside keypoint), world."""
    object_id: np.ndarray | None
    """(T, K) int32: index of the nearest object in ``meshes`` (-1: none within the query distance)."""
    face: np.ndarray | None
    """(T, K) int32: triangle of that object holding the closest point (-1: none)."""
    force: np.ndarray | None
    """(T, K) float32 N: barrier force of the keypoint's taxel, angle-gated."""
    slip_speed: np.ndarray | None
    """(T, K) float32 m/s: tangential speed of the keypoint relative to the object's surface point."""
    binary: np.ndarray | None
    """(T, K) uint8: force > ``cfg.binary_threshold``."""
    link_binary: np.ndarray | None
    """(T, L) uint8: any keypoint of the link is in binary contact."""
    link_force: np.ndarray | None
    """(T, L) float32 N: sum of the link's keypoint forces."""
    contacts: np.ndarray | None
    """(N, 2) int64: (frame, keypoint) of every binary contact, sorted; complete unless ``overflow``."""
    overflow: bool
    """True when some batch had more binary contacts than its capacity (``cfg.contact_capacity``; ``contacts`` is then incomplete)."""
    contacts_dropped: int
    """Number of binary contacts missing from ``contacts`` because of overflow (dense arrays are complete)."""


class _Staged:
    """A device array plus a host view of it (the array itself on CPU, a pinned mirror on CUDA)."""

    def __init__(self, shape: tuple[int, ...], dtype, device: wp.Device):
        self.dev = wp.empty(shape, dtype=dtype, device=device)  # every launch overwrites (or zeroes) what it reads
        self.host = self.dev if device.is_cpu else wp.empty(shape, dtype=dtype, device="cpu", pinned=True)
        self.np = self.host.numpy()  # a view: writes go to the host array

    def upload(self) -> None:
        if self.host is not self.dev:
            wp.copy(self.dev, self.host)

    def download(self, rows: int | None = None) -> None:
        """Copy the device array to the host mirror: all of it, or its first ``rows`` rows."""
        if self.host is not self.dev:
            if rows is None:
                wp.copy(self.host, self.dev)
            elif rows:
                wp.copy(self.host, self.dev, count=rows * (self.dev.size // self.dev.shape[0]))


@dataclass
class Footprint:
    """Where each of K keypoints samples its taxel (the kernel's ``footprint``): radius (K,) m; neighbour (K,)
    int, the keypoint its tangent axis points to (-1: a world axis); drop (K, FOOTPRINT_SAMPLES) m, how far
    each ring sample lies below the tangent plane on the link (above ``NO_SAMPLE``: off the link)."""

    radius: np.ndarray
    neighbour: np.ndarray
    drop: np.ndarray

    @classmethod
    def flat(cls, kp_area: np.ndarray) -> Footprint:
        """The disc of each taxel's area, ``sqrt(area / pi)``, in a flat tangent plane."""
        K = len(kp_area)
        return cls(np.sqrt(np.asarray(kp_area, np.float64) / np.pi), np.full(K, -1), np.zeros((K, FOOTPRINT_SAMPLES)))


class ContactEngine:
    """Buffers for ``batch_frames`` frames of K keypoints against ``meshes``, and the launch.

    :meth:`compute` runs it over any number of frames (as :func:`compute` does, with the buffers
    kept across calls); benchmarks time :meth:`launch` alone.
    ``per_frame``: the kernel's thread layout (see :func:`~fbi_data.contact.kernels.contact_kernel`);
    default one thread per frame on the CPU, one per (frame, keypoint) on CUDA.
    ``kp_footprint``: each taxel's footprint (``ContactConfig.taxel_footprint``, :class:`Footprint`); default
    the flat disc of the taxel's area (replay lays it on the link's surface, ``fbi_data.layouts.footprint``).
    """

    def __init__(
        self,
        meshes: ContactMeshes,
        cfg: ContactConfig,
        num_keypoints: int,
        kp_link: np.ndarray | None,
        num_links: int | None,
        kp_area: np.ndarray | None,
        batch_frames: int,
        device: str,
        per_frame: bool | None = None,
        kp_footprint: Footprint | None = None,
    ):
        self.device = wp.get_device(device)
        if str(self.device) != meshes.device:
            raise ValueError(f"compute: device {self.device} differs from the meshes' device {meshes.device}")
        kp_link, num_links, kp_area = _validate_layout(num_keypoints, kp_link, num_links, kp_area, cfg)
        self.meshes, self.cfg = meshes, cfg
        self.num_keypoints, self.num_links = num_keypoints, num_links
        self.kp_link = wp.array(kp_link.astype(np.int32), dtype=wp.int32, device=self.device)
        self.kp_area = wp.array(kp_area.astype(np.float64), dtype=wp.float64, device=self.device)
        fp = kp_footprint if kp_footprint is not None else Footprint.flat(kp_area)
        if fp.radius.shape != (num_keypoints,) or fp.drop.shape != (num_keypoints, FOOTPRINT_SAMPLES):
            raise ValueError(f"compute: kp_footprint must cover the {num_keypoints} keypoints, got {fp.radius.shape}")
        self.kp_footprint = wp.array(fp.radius.astype(np.float64), dtype=wp.float64, device=self.device)
        self.kp_neighbour = wp.array(fp.neighbour.astype(np.int32), dtype=wp.int32, device=self.device)
        self.kp_drop = wp.array(fp.drop.astype(np.float64), dtype=wp.float64, device=self.device)
        self.per_frame = self.device.is_cpu if per_frame is None else per_frame
        self.kernel = contact_kernel(cfg.angular_weighting, cfg.sign_method == "winding", self.per_frame, cfg.taxel_footprint)
        self.batch_frames = 0
        self.allocations = 0  # times the batch buffers were (re)allocated: once, unless a larger batch came
        self._inputs: tuple | None = None
        self.reserve(batch_frames)

    def reserve(self, batch_frames: int) -> None:
        """Buffers for batches of up to ``batch_frames`` frames: kept when they are large enough, else
        allocated again at that size (they never shrink)."""
        if batch_frames <= self.batch_frames:
            return
        B, K, M, L = batch_frames, self.num_keypoints, self.meshes.num_objects, self.num_links
        self.batch_frames = B
        dev = self.device
        # inputs: on CUDA staged batches (row 0: the frame before the batch, row B + 1 the one after: the
        # previous frames of slip lie there); on the CPU the kernel reads the caller's arrays in place (see stage)
        self._staged_inputs = None if dev.is_cpu else tuple(
            _Staged((B + 2, n), dtype, dev) for n, dtype in ((K, wp.vec3d), (K, wp.vec3d), (M, wp.mat33d), (M, wp.vec3d))
        )
        self._staged_prev = None if dev.is_cpu else _Staged((B,), wp.int32, dev)
        self.outputs = {
            "distance": _Staged((B, K), wp.float32, dev),
            "closest_point": _Staged((B, K), wp.vec3, dev),
            "contact_normal": _Staged((B, K), wp.vec3, dev),
            "object_id": _Staged((B, K), wp.int32, dev),
            "face": _Staged((B, K), wp.int32, dev),
            "force": _Staged((B, K), wp.float32, dev),
            "slip_speed": _Staged((B, K), wp.float32, dev),
            "binary": _Staged((B, K), wp.uint8, dev),
            "link_binary": _Staged((B, L), wp.uint8, dev),
            "link_force": _Staged((B, L), wp.float32, dev),
        }
        self.contact_capacity = B * K if self.cfg.contact_capacity is None else self.cfg.contact_capacity
        self.contacts = _Staged((self.contact_capacity,), wp.vec2i, dev)
        self.count = _Staged((1,), wp.int32, dev)
        self.allocations += 1

    def stage(self, kp: np.ndarray, kpn: np.ndarray, rot: np.ndarray, pos: np.ndarray, prev: np.ndarray,
              start: int, stop: int) -> int:
        """Make frames ``start:stop`` the kernel's input: ``kp (T, K, 3)``, ``kpn (T, K, 3)``,
        ``rot (T, M, 3, 3)``, ``pos (T, M, 3)``, float64, and ``prev (T,) int32``, the frame each frame's
        slip is taken against (within one frame of it: see :func:`previous_frames`); returns the number of frames.

        On CUDA the frames are copied to the device (the keypoints on the device itself when they are CUDA
        tensors); on the CPU the kernel reads the arrays in place
        (C-contiguous float64 ones without a copy), so they must stay alive until :meth:`launch`."""
        n = stop - start
        if self._staged_inputs is None:
            arrays = tuple(
                wp.array(np.ascontiguousarray(a, dtype=np.float64), dtype=dtype, device=self.device, copy=False)
                for a, dtype in ((kp, wp.vec3d), (kpn, wp.vec3d), (rot, wp.mat33d), (pos, wp.vec3d))
            )
            prev_rows = wp.array(np.ascontiguousarray(prev[start:stop], dtype=np.int32), dtype=wp.int32,
                                 device=self.device, copy=False)
            self._inputs = (*arrays, start, prev_rows)
            return n
        T = len(kp)
        before, after = max(start - 1, 0), min(stop, T - 1)
        on_device = False
        for staged, arr in zip(self._staged_inputs, (kp, kpn, rot, pos), strict=True):
            device = _is_device_tensor(arr)  # then copied on the device into the staged array itself
            rows = wp.to_torch(staged.dev) if device else staged.np
            rows[0] = arr[before]
            rows[1 : n + 1] = arr[start:stop]
            rows[n + 1] = arr[after]
            if device:
                on_device = True
            else:
                staged.upload()
        # staged row of frame i is i - start + 1 (the frame after the batch: row n + 1)
        self._staged_prev.np[:n] = prev[start:stop] - start + 1
        self._staged_prev.upload()
        if on_device:  # the device copies ran on torch's stream, the kernel runs on Warp's: done before it starts
            import torch

            torch.cuda.current_stream(kp.device).synchronize()
        self._inputs = (*(staged.dev for staged in self._staged_inputs), 1, self._staged_prev.dev)
        return n

    def launch(self, n: int, dt: float, frame_offset: int, into: dict[str, np.ndarray] | None = None) -> None:
        """Run the kernel on the ``n`` staged frames (frame indices reported from ``frame_offset``).

        ``into`` (CPU only): host arrays of ``n`` frames per output that the kernel writes directly,
        instead of the staged outputs (saves the copies of :meth:`fetch`)."""
        cfg = self.cfg
        if self._inputs is None:
            raise RuntimeError("ContactEngine.launch: call stage() first")
        kp, kpn, rot, pos, row0, prev_rows = self._inputs
        if into is None:
            out = {name: staged.dev for name, staged in self.outputs.items()}
        else:
            out = {name: wp.array(into[name], dtype=self.outputs[name].dev.dtype, device=self.device, copy=False)
                   for name in self.outputs}
        out["link_binary"].zero_()
        out["link_force"].zero_()
        self.count.dev.zero_()
        m = self.meshes
        wp.launch(
            self.kernel,
            dim=(n,) if self.per_frame else (n, self.num_keypoints),
            inputs=[
                m.mesh_ids, m.verts64, m.tris, m.pseudonormals, m.face_offset, self.kp_link, self.kp_area,
                self.kp_footprint, self.kp_neighbour, self.kp_drop, cfg.query_distance, cfg.winding_accuracy, cfg.d_hat, cfg.d_ext, cfg.kappa,
                math.cos(cfg.max_angle), 1.0 / dt, cfg.binary_threshold, frame_offset, self.contact_capacity,
                row0, prev_rows, kp, kpn, rot, pos,
            ],
            outputs=[
                out["distance"], out["closest_point"], out["contact_normal"], out["object_id"],
                out["face"], out["force"], out["slip_speed"], out["binary"],
                out["link_binary"], out["link_force"], self.contacts.dev, self.count.dev,
            ],
            device=self.device,
        )

    def fetch(self, n: int, result: dict[str, np.ndarray] | None, start: int,
              contacts: bool = True) -> tuple[np.ndarray, int]:
        """Copy the first ``n`` frames of the outputs named in ``result`` into ``result[name][start:start+n]``
        (``None``: the launch wrote them there itself); returns (contacts, dropped), the contact list
        copied only when ``contacts``."""
        wanted = [] if result is None else [(self.outputs[name], out) for name, out in result.items()]
        for staged, _ in wanted:
            staged.download(n)
        self.count.download()
        wp.synchronize_device(self.device)  # device-to-host copies are asynchronous on CUDA
        for staged, out in wanted:
            out[start : start + n] = staged.np[:n]
        count = int(self.count.np[0])
        kept = min(count, self.contact_capacity)
        if kept and contacts:
            self.contacts.download(kept)
            wp.synchronize_device(self.device)
        return self.contacts.np[:kept if contacts else 0].astype(np.int64), count - kept

    def compute(self, kp_world: np.ndarray, kp_normal_world: np.ndarray, obj_poses: np.ndarray, dt: float,
                episode_lengths: list[int] | None = None, fields: Collection[str] | None = None) -> ContactResult:
        """:func:`compute` with this engine's meshes, layout and buffers (grown to ``min(cfg.batch_frames, T)``
        frames when smaller): a replayer keeps one engine per object and calls this for every batch.

        ``kp_world`` and ``kp_normal_world`` may also be torch tensors on this engine's CUDA device (a CUDA
        replay's forward kinematics): they are then checked and staged there, never copied to the host.

        ``fields``: the :class:`ContactResult` arrays to return (names from :data:`RESULT_FIELDS`; default
        all); the others are None and, on CUDA, never leave the device. ``overflow`` and
        ``contacts_dropped`` are always set."""
        return self._compute(*_validate_frames(kp_world, kp_normal_world, obj_poses, self.meshes, dt), dt,
                             episode_lengths, fields)

    def _compute(self, kp_world: np.ndarray, kp_normal_world: np.ndarray, obj_poses: np.ndarray, dt: float,
                 episode_lengths: list[int] | None, fields: Collection[str] | None = None) -> ContactResult:
        """:meth:`compute` on frames :func:`_validate_frames` passed."""
        fields = RESULT_FIELDS if fields is None else tuple(fields)
        unknown = sorted(set(fields) - set(RESULT_FIELDS))
        if unknown:
            raise ValueError(f"compute: unknown fields {unknown}; known: {', '.join(RESULT_FIELDS)}")
        T, K, _ = kp_world.shape
        if K != self.num_keypoints:
            raise ValueError(f"compute: kp_world has {K} keypoints, the engine's layout {self.num_keypoints}")
        lengths = [T] if episode_lengths is None else list(episode_lengths)
        if sum(lengths) != T or min(lengths) < 1:
            raise ValueError(f"compute: episode_lengths must be >= 1 each and sum to T = {T}, got {lengths}")
        prev = previous_frames(lengths)
        rot_all = quat_to_matrix(obj_poses[..., 3:7])
        pos_all = np.ascontiguousarray(obj_poses[..., :3])  # contiguous once: the CPU stage reads it in place
        self.reserve(min(self.cfg.batch_frames, T))
        B = self.batch_frames
        # fresh host arrays per call, shaped and typed as the engine's outputs: the caller keeps them (a
        # replay's writer thread reads them later)
        result = {name: np.empty((T,) + staged.np.shape[1:], staged.np.dtype)
                  for name, staged in self.outputs.items() if name in fields}
        # on the CPU the kernel writes straight into host arrays (no device copy to make): those asked for,
        # and the engine's own output buffers (host memory there) for the rest
        direct = self.device.is_cpu
        scratch = {} if not direct else {name: staged.np for name, staged in self.outputs.items() if name not in result}
        want_contacts = "contacts" in fields
        contacts, dropped = [], 0
        for start in range(0, T, B):
            stop = min(start + B, T)
            n = self.stage(kp_world, kp_normal_world, rot_all, pos_all, prev, start, stop)
            into = None if not direct else {**{k: v[start:stop] for k, v in result.items()},
                                            **{k: v[:n] for k, v in scratch.items()}}
            self.launch(n, dt, start, into=into)
            batch_contacts, batch_dropped = self.fetch(n, None if direct else result, start, want_contacts)
            contacts.append(batch_contacts)
            dropped += batch_dropped
        contacts_all = None
        if want_contacts:
            contacts_all = np.concatenate(contacts) if contacts else np.zeros((0, 2), np.int64)
            contacts_all = contacts_all[np.lexsort((contacts_all[:, 1], contacts_all[:, 0]))]
        return ContactResult(**{name: result.get(name) for name in self.outputs},
                             contacts=contacts_all, overflow=dropped > 0, contacts_dropped=dropped)


def previous_frames(episode_lengths: list[int] | np.ndarray) -> np.ndarray:
    """``prev (T,) int32``: the frame each frame's slip is measured against, for episodes of these lengths
    laid end to end: the frame before, and for an episode's first frame its second (the forward
    difference: the same speed), its only frame for a one-frame episode. Slip never crosses episodes."""
    lengths = np.asarray(episode_lengths, dtype=np.int64)
    prev = np.arange(int(lengths.sum()), dtype=np.int64) - 1
    first = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    prev[first] = first + np.minimum(1, lengths - 1)
    return prev.astype(np.int32)


def _is_device_tensor(x) -> bool:
    """Whether ``x`` is a torch tensor on a CUDA device (without importing torch for numpy inputs)."""
    return type(x).__module__.startswith("torch") and x.is_cuda


def _keypoint_frames(x, device: wp.Device):
    """float64 keypoint frames: a torch tensor on ``device`` when it is a CUDA one and ``x`` a CUDA tensor
    (it stays there), else a numpy array (a tensor elsewhere is copied to the host)."""
    if type(x).__module__.startswith("torch"):
        if device.is_cuda and x.is_cuda:
            import torch

            return x.detach().to(wp.device_to_torch(device), torch.float64)
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _all_finite(x) -> bool:
    if _is_device_tensor(x):
        import torch

        return bool(torch.isfinite(x).all())
    return bool(np.all(np.isfinite(x)))


def _validate_frames(kp_world, kp_normal_world, obj_poses, meshes, dt):
    """The frames of a :func:`compute` as float64 arrays (the keypoints as CUDA tensors where they came
    as such, on the meshes' CUDA device), obj_poses (T, M, 7), or a ValueError."""
    device = wp.get_device(meshes.device)
    kp_world = _keypoint_frames(kp_world, device)
    kp_normal_world = _keypoint_frames(kp_normal_world, device)
    obj_poses = np.asarray(obj_poses, dtype=np.float64)
    if kp_world.ndim != 3 or kp_world.shape[2] != 3 or kp_world.shape[0] < 1 or kp_world.shape[1] < 1:
        raise ValueError(f"compute: kp_world must be (T, K, 3) with T, K >= 1, got {tuple(kp_world.shape)}")
    T, K, _ = kp_world.shape
    if tuple(kp_normal_world.shape) != tuple(kp_world.shape):
        raise ValueError(f"compute: kp_normal_world must be {tuple(kp_world.shape)} like kp_world, "
                         f"got {tuple(kp_normal_world.shape)}")
    M = meshes.num_objects
    if obj_poses.ndim == 2 and M == 1:
        obj_poses = obj_poses[:, None, :]
    if obj_poses.shape != (T, M, 7):
        raise ValueError(f"compute: obj_poses must be (T, M, 7) = ({T}, {M}, 7), got {obj_poses.shape}")
    for name, arr in (("kp_world", kp_world), ("kp_normal_world", kp_normal_world), ("obj_poses", obj_poses)):
        if not _all_finite(arr):
            raise ValueError(f"compute: {name} contains non-finite values")
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"compute: dt must be a positive time step in s, got {dt!r}")
    return kp_world, kp_normal_world, obj_poses


def _validate_layout(K, kp_link, num_links, kp_area, cfg):
    """The layout of K keypoints with its defaults filled in (one link; ``cfg.default_area``), or a ValueError."""
    if kp_link is None:
        kp_link = np.zeros(K, dtype=np.int32)
        num_links = 1 if num_links is None else num_links
    kp_link = np.asarray(kp_link)
    if kp_link.shape != (K,) or not np.issubdtype(kp_link.dtype, np.integer):
        raise ValueError(f"compute: kp_link must be an integer array of shape ({K},), got {kp_link.shape} {kp_link.dtype}")
    if num_links is None:
        num_links = int(kp_link.max()) + 1
    if kp_link.min() < 0 or kp_link.max() >= num_links:
        raise ValueError(f"compute: kp_link values must lie in 0..num_links-1 = 0..{num_links - 1}")
    kp_area = np.full(K, cfg.default_area) if kp_area is None else np.asarray(kp_area, dtype=np.float64)
    if kp_area.shape != (K,) or not np.all(kp_area > 0):
        raise ValueError(f"compute: kp_area must be ({K},) with positive m^2 values, got {kp_area.shape}")
    return kp_link, int(num_links), kp_area


def compute(
    kp_world: np.ndarray,
    kp_normal_world: np.ndarray,
    obj_poses: np.ndarray,
    meshes: ContactMeshes,
    cfg: ContactConfig | None = None,
    kp_link: np.ndarray | None = None,
    num_links: int | None = None,
    kp_area: np.ndarray | None = None,
    dt: float = 1.0 / 25.0,
    device: str | None = None,
    episode_lengths: list[int] | None = None,
) -> ContactResult:
    """Contact readings at every keypoint and frame.

    Args:
        kp_world: (T, K, 3) m keypoint positions, world frame.
        kp_normal_world: (T, K, 3) unit outward normals of the hand surface at the keypoints, world.
        obj_poses: (T, M, 7) world poses ``[x, y, z, qw, qx, qy, qz]`` of the M objects in ``meshes``.
        meshes: object meshes from :meth:`ContactMeshes.build`, on ``device``.
        cfg: model parameters (defaults: :class:`ContactConfig`).
        kp_link: (K,) int link index of each keypoint (default: all 0, one link).
        num_links: L, number of links (default: ``kp_link.max() + 1``).
        kp_area: (K,) m^2 taxel areas (default: ``cfg.default_area``).
        dt: s between consecutive frames (``1 / control_hz``), for slip speed.
        device: Warp device; defaults to the meshes' device.
        episode_lengths: the T frames are these episodes laid end to end (default: one episode), so that
            slip is never taken across an episode boundary (see :func:`previous_frames`).
    """
    cfg = ContactConfig() if cfg is None else cfg
    frames = _validate_frames(kp_world, kp_normal_world, obj_poses, meshes, dt)
    T, K, _ = frames[0].shape
    engine = ContactEngine(meshes, cfg, K, kp_link, num_links, kp_area, min(cfg.batch_frames, T), device or meshes.device)
    return engine._compute(*frames, dt, episode_lengths)
