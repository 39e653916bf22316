"""Reusable device buffers of the stage engines: views keep their allocation alive."""

from __future__ import annotations

import gc

import numpy as np
import warp as wp

from fbi_data.warp_buffers import Buffer


def test_a_view_outlives_its_buffer():
    """Results read after the engine that owns the buffer is gone are still the results: an engine's
    outputs are views, and a view must not point into freed memory (the allocator hands it out again)."""
    wp.init()
    want = np.arange(4096 * 3, dtype=np.float32).reshape(4096, 3)
    buf = Buffer(wp.vec3, "cpu")
    view = buf.put(want)
    host = view.numpy()
    torch_view = wp.to_torch(view)
    del buf, view
    gc.collect()
    others = [wp.full(4096, wp.vec3(-1.0, -1.0, -1.0), dtype=wp.vec3, device="cpu") for _ in range(8)]
    np.testing.assert_array_equal(host, want)
    np.testing.assert_array_equal(torch_view.numpy(), want)
    assert all(np.all(o.numpy() == -1) for o in others)


def test_views_grow_the_buffer_only_for_more_room():
    buf = Buffer(wp.float32, "cpu")
    buf.view((10, 10))
    buf.view((5, 5))
    assert buf.allocations == 1
    buf.view((20, 10))
    assert buf.allocations == 2 and buf.capacity >= 200
