"""The CPU fast paths of fbi_learn.layers against the direct computation they replace."""

import numpy as np
import pytest
import torch
from torch import nn

from fbi_learn.layers import Linear, broadcast_linear, gather, knn, max_pool, mlp, nearest, pool_max


def _dense_knn(query: torch.Tensor, points: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Distances and indices of the k nearest points, from the whole float64 distance matrix."""
    d = (query.double()[:, :, None] - points.double()[:, None]).norm(dim=-1)  # (B, Q, N), no expansion rounding
    return d.sort(dim=-1, stable=True)[0][..., :k], d


@pytest.mark.parametrize("k", [1, 8, 200])
def test_knn_is_the_exact_nearest_search_on_replayed_clouds(replayed_store, k):
    from fbi_learn.dataset import open_store

    a = open_store(replayed_store, ("point_cloud", "keypoints", "point_flow")).arrays
    t = np.array([2, 30, 77])
    p0, p1 = torch.from_numpy(a["point_cloud"][t]), torch.from_numpy(a["point_cloud"][t + 1])
    moved = p0 + torch.from_numpy(a["point_flow"][t])
    kp = torch.from_numpy(a["keypoints"][t + 1])  # (3, 456, 3): more queries than points
    for query, points in ((p0, p1), (kp, moved), (p1, torch.cat([p0, p1], 1))):
        idx = knn(query, points, k)
        kk = min(k, points.shape[1])
        want, d = _dense_knn(query, points, kk)
        assert idx.shape == (*query.shape[:2], kk) and idx.dtype == torch.int64
        got = d.gather(-1, idx)  # the found points' exact distances: the k smallest, nearest first
        assert torch.allclose(got, want, rtol=1e-12, atol=0)
        assert all(len(set(r.tolist())) == kk for r in idx.flatten(0, 1))  # no point twice
    # float32 dense search (the GPU path): the same points wherever its rounding leaves no near tie
    dense = torch.cdist(p0, p1).topk(min(k, p1.shape[1]), largest=False).indices
    fast = knn(p0, p1, k)
    assert (dense == fast).float().mean() > 0.99


def test_knn_keeps_the_gradient_free_and_works_on_float64():
    torch.manual_seed(0)
    q = torch.rand(2, 50, 3, dtype=torch.float64, requires_grad=True)
    p = torch.rand(2, 70, 3, dtype=torch.float64)
    idx = knn(q, p, 3)
    assert not idx.requires_grad
    assert torch.equal(idx, _dense_knn(q.detach(), p, 3)[1].argsort(dim=-1, stable=True)[..., :3])  # random: no ties


@pytest.mark.parametrize("k", [1, 3, 4])
def test_knn_breaks_ties_in_index_order_as_a_stable_sort(k):
    """Every point twice (a static point is at the same place in P(t-1) and P(t)): ties inside the k found
    and across the k-th, which the k-d tree alone would order as it may."""
    torch.manual_seed(1)
    p = torch.rand(2, 40, 3).repeat(1, 2, 1)[:, torch.randperm(80)]
    q = torch.cat([p[:, :10], torch.rand(2, 10, 3)], 1)  # queries on a point and between points
    want = _dense_knn(q, p, k)[1].argsort(dim=-1, stable=True)[..., :k]
    assert torch.equal(knn(q, p, k), want)


def test_narrow_input_linear_has_nn_linears_values_gradients_and_state_dict():
    torch.manual_seed(0)
    ref, fast = nn.Linear(7, 64), Linear(7, 64)
    fast.load_state_dict(ref.state_dict())
    assert set(fast.state_dict()) == {"weight", "bias"}
    x = torch.randn(4, 300, 8, 7, requires_grad=True)
    g = torch.randn(4, 300, 8, 64)
    outs = []
    for layer in (ref, fast):
        x.grad = None
        y = layer(x)
        y.backward(g)
        outs.append((y.detach(), x.grad.clone(), layer.weight.grad.clone(), layer.bias.grad.clone()))
    (y0, gx0, gw0, gb0), (y1, gx1, gw1, gb1) = outs
    assert torch.equal(y0, y1)
    assert torch.allclose(gx0, gx1, rtol=1e-5, atol=1e-6)
    assert torch.allclose(gw0, gw1, rtol=1e-4, atol=1e-3) and gw0.abs().max() > 10  # sums over 9,600 rows
    assert torch.allclose(gb0, gb1, rtol=1e-4, atol=1e-3)
    with torch.no_grad():  # no graph: the plain product
        assert torch.equal(fast(x), ref(x))


def test_max_pool_moves_the_trailing_relu_after_the_maximum_bitwise():
    torch.manual_seed(0)
    net = mlp([5, 16, 8], last_act=True)
    x = torch.randn(3, 40, 6, 5)
    grads = []
    for fn in (lambda: net(x).amax(2), lambda: max_pool(net, x, 2)):
        net.zero_grad()
        y = fn()
        (y * torch.arange(8.0)).sum().backward()
        grads.append((y.detach(), [p.grad.clone() for p in net.parameters()]))
    assert torch.equal(grads[0][0], grads[1][0]) and (grads[0][0] == 0).any()  # some pooled channels are cut
    assert all(torch.equal(a, b) for a, b in zip(grads[0][1], grads[1][1]))


def test_broadcast_linear_is_the_linear_of_the_expanded_concatenation():
    torch.manual_seed(0)
    layer = nn.Linear(10 + 4, 6)
    x, g = torch.randn(3, 50, 10, requires_grad=True), torch.randn(3, 4, requires_grad=True)
    ref = layer(torch.cat([x, g[:, None].expand(-1, 50, -1)], -1))
    got = broadcast_linear(layer, x, g)
    assert torch.allclose(got, ref, atol=1e-6)
    w = torch.randn_like(ref)
    gr = torch.autograd.grad((ref * w).sum(), (x, g, layer.weight, layer.bias))
    gg = torch.autograd.grad((got * w).sum(), (x, g, layer.weight, layer.bias))
    assert all(torch.allclose(a, b, rtol=1e-5, atol=1e-5) for a, b in zip(gr, gg))


def test_gather_is_advanced_indexing_in_values_and_gradient():
    torch.manual_seed(0)
    x = torch.randn(3, 50, 4, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 50, (3, 20, 6))  # repeats: gradients accumulate
    w = torch.randn(3, 20, 6, 4, dtype=torch.float64)
    got = gather(x, idx)
    want = x[torch.arange(3)[:, None, None], idx]
    assert torch.equal(got, want)
    g_got, = torch.autograd.grad((got * w).sum(), x)
    g_want, = torch.autograd.grad((want * w).sum(), x)
    assert torch.allclose(g_got, g_want, rtol=1e-12, atol=1e-12) and (g_want.abs().amax(-1) > 0).float().mean() < 1
    assert torch.equal(gather(x.detach(), idx[:, :, 0]), want.detach()[:, :, 0])  # (B, Q) indices too


def test_pool_max_has_amaxs_values_and_parameter_gradients_with_copied_rows():
    """With a gradient, ``max``; rows that are copies of one input (a point twice in a neighbourhood)
    tie, and the parameters' gradients equal amax's shared ones."""
    torch.manual_seed(0)
    net = mlp([5, 16, 8])
    x = torch.randn(3, 40, 6, 5)
    x[:, :, 3] = x[:, :, 1]  # every neighbourhood holds one input twice
    grads = []
    for pool in (lambda h: h.amax(2), lambda h: pool_max(h, 2)):
        net.zero_grad()
        y = pool(net(x))
        (y * torch.arange(8.0)).sum().backward()
        grads.append((y.detach(), [p.grad.clone() for p in net.parameters()]))
    assert torch.equal(grads[0][0], grads[1][0])
    assert all(torch.allclose(a, b, rtol=1e-5, atol=1e-6) for a, b in zip(grads[0][1], grads[1][1]))
    with torch.no_grad():
        assert torch.equal(pool_max(net(x), 1, keepdim=True), net(x).amax(1, keepdim=True))


def test_nearest_finds_a_nearest_point_at_knns_distance():
    torch.manual_seed(2)
    p = torch.rand(2, 60, 3).repeat(1, 2, 1)  # every point twice: ties
    q = torch.cat([p[:, :10], torch.rand(2, 30, 3)], 1)
    got = nearest(q, p)
    assert got.shape == (2, 40, 1) and got.dtype == torch.int64
    d = (q[:, :, None] - p[:, None]).norm(dim=-1)
    assert torch.equal(d.gather(-1, got), d.gather(-1, knn(q, p, 1)))


def test_searches_and_gather_take_empty_batches_and_int16_indices():
    p, q = torch.rand(0, 30, 3), torch.rand(0, 7, 3)
    assert knn(q, p, 4).shape == (0, 7, 4) and nearest(q, p).shape == (0, 7, 1)
    x = torch.randn(2, 30, 3, requires_grad=True)
    idx = knn(torch.rand(2, 7, 3), x.detach(), 4)
    got = gather(x, idx.to(torch.int16))  # as the neighbour cache keeps them
    (g16,) = torch.autograd.grad(got.sum(), x)
    (g64,) = torch.autograd.grad(gather(x, idx).sum(), x)
    assert torch.equal(got, gather(x, idx)) and torch.equal(g16, g64)
