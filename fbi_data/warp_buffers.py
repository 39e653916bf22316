"""Device buffers that stage engines own and reuse across calls (see docs/replay.md, "Stage engines").

A :class:`Buffer` is one flat Warp allocation of one dtype on one device; :meth:`Buffer.view` gives an
array of any shape over it, growing it (never shrinking) when the shape needs more room, so a stage
sized for its largest batch allocates nothing for the batches after it. On CUDA a buffer may carry a
pinned host mirror for asynchronous copies; on the CPU the mirror is the device array itself.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp


class Buffer:
    """A reusable flat Warp array of ``dtype`` on ``device``, viewed with any shape.

    ``mirror``: on CUDA, keep a pinned host copy of the same capacity for :meth:`host`, :meth:`upload`
    and :meth:`download` (on the CPU the device array is its own mirror). ``allocations`` counts the device allocations made (tests check reuse)."""

    def __init__(self, dtype, device: wp.Device | str, mirror: bool = False):
        self.dtype, self.device, self.mirror = dtype, wp.get_device(device), mirror
        self.capacity = 0  # elements
        self.allocations = 0
        self._dev: wp.array | None = None
        self._host: wp.array | None = None

    def _fit(self, size: int) -> None:
        if size <= self.capacity:
            return
        # a little headroom, so a run of slowly growing batches does not allocate at every one
        self.capacity = max(size, int(self.capacity * 1.25))
        self._dev = wp.empty(self.capacity, dtype=self.dtype, device=self.device)
        if self.device.is_cpu:
            self._host = self._dev
        elif self.mirror:
            self._host = wp.empty(self.capacity, dtype=self.dtype, device="cpu", pinned=True)
        self.allocations += 1

    def _over(self, base: wp.array, shape: tuple[int, ...]) -> wp.array:
        view = wp.array(ptr=base.ptr, dtype=self.dtype, shape=shape, device=base.device,
                        capacity=math.prod(shape) * wp.types.type_size_in_bytes(self.dtype), copy=False)
        # a view (and the numpy / torch arrays made from it) keeps its allocation alive, as Warp's own
        # views do: results read after their engine is gone are not freed memory
        view._ref = base
        return view

    def view(self, shape: tuple[int, ...]) -> wp.array:
        """The device array of ``shape`` over this buffer (valid until the next :meth:`view` that grows it)."""
        shape = tuple(int(n) for n in shape)
        self._fit(max(math.prod(shape), 1))
        return self._over(self._dev, shape)

    def host(self, shape: tuple[int, ...]) -> np.ndarray:
        """A numpy view of the host mirror's first ``prod(shape)`` elements (the device array itself on
        the CPU), shaped ``shape`` (plus the dtype's own length, for vectors)."""
        shape = tuple(int(n) for n in shape)
        self._fit(max(math.prod(shape), 1))
        if self._host is None:
            raise ValueError("Buffer.host: a CUDA buffer made without mirror=True has no host copy")
        return self._over(self._host, shape).numpy()

    def upload(self, size: int) -> None:
        """Copy the mirror's first ``size`` elements to the device (asynchronous on CUDA)."""
        if self._host is not self._dev and size:
            wp.copy(self._dev, self._host, count=size)

    def download(self, size: int) -> None:
        """Copy the device's first ``size`` elements to the mirror (asynchronous on CUDA: synchronise
        the device before reading the mirror)."""
        if self._host is not self._dev and size:
            wp.copy(self._host, self._dev, count=size)

    def put(self, values: np.ndarray) -> wp.array:
        """``values`` on the device in this buffer, as an array of their shape (the dtype's vector length
        excluded): written into the mirror and uploaded. On the CPU that is one host copy."""
        values = np.asarray(values)
        trailing = len(getattr(self.dtype, "_shape_", ()))  # a vector's or matrix's own axes
        shape = values.shape[: values.ndim - trailing]
        self.host(shape)[...] = values
        self.upload(math.prod(shape))
        return self.view(shape)
