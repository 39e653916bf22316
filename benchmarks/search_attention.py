"""The Flow2Tactile search's single-query cross-attention, forward and backward, against named peers.

Each keypoint's query attends to its k gathered tokens (``TactileSearch.attend``). Timed in the same
run, with the same module and inputs, milliseconds per forward + backward call (median of
``--repeats``):

* ``nn.MultiheadAttention``: the module itself on B * K sequences of one query;
* ``tokens projected``: the same attention written out with the key and value projections applied to
  all B * K * k tokens (``attend`` up to the fifteenth session);
* ``attend``: this tree's, with the projections moved onto the B * K queries.

Shapes: the presets' search sizes on the example store (456 keypoints), at ``tiny``'s and ``cpu``'s
batch 8 and at batch 16 for ``paper``'s widths. The table gives each peer's time over ``attend``'s,
and the largest difference of outputs and input gradients from the module's.

    python benchmarks/search_attention.py [--threads 1] [--device cuda]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import torch
from torch import nn
from torch.nn import functional as F

from fbi_learn.config import make_config
from fbi_learn.flow2tactile import TactileSearch

#: (name, preset, batch) of each row
ROWS = (("tiny", "tiny", 8), ("cpu", "cpu", 8), ("paper, batch 16", "paper", 16))


def tokens_projected(mha: nn.MultiheadAttention, q: torch.Tensor, tok: torch.Tensor) -> torch.Tensor:
    """The attention with the projections applied to every token (the peer)."""
    heads, dim = mha.num_heads, q.shape[-1]
    w_q, w_k, w_v = mha.in_proj_weight.chunk(3)
    b_q, b_k, b_v = mha.in_proj_bias.chunk(3)
    qh = F.linear(q, w_q, b_q).unflatten(-1, (heads, dim // heads))[:, :, None]
    kh = F.linear(tok, w_k, b_k).unflatten(-1, (heads, dim // heads))
    vh = F.linear(tok, w_v, b_v).unflatten(-1, (heads, dim // heads))
    att = ((qh * kh).sum(-1) * (dim // heads) ** -0.5).softmax(2)
    return mha.out_proj((att[..., None] * vh).sum(2).flatten(-2))


def module(mha: nn.MultiheadAttention, q: torch.Tensor, tok: torch.Tensor) -> torch.Tensor:
    b, k, n, d = tok.shape
    seq = tok.reshape(b * k, n, d)
    return mha(q.reshape(b * k, 1, d), seq, seq, need_weights=False)[0].view(b, k, d)


def timed(fn, q: torch.Tensor, tok: torch.Tensor, grad: torch.Tensor, repeats: int, sync) -> tuple[float, list]:
    def call():
        qi, ti = q.clone().requires_grad_(True), tok.clone().requires_grad_(True)
        out = fn(qi, ti)
        out.backward(grad)
        return [out.detach(), qi.grad, ti.grad]

    call()
    times = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        call()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), call()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: torch's default)")
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    print(f"{args.device}, {torch.get_num_threads()} threads; ms per forward + backward, median of {args.repeats}")
    print(f"{'shapes':<26} {'attend':>8} {'tokens projected':>17} {'nn.MHA':>8} {'proj / attend':>14} "
          f"{'MHA / attend':>13} {'max diff':>9}")
    for name, preset, batch in ROWS:
        cfg = make_config(preset).flow2tactile
        torch.manual_seed(0)
        search = TactileSearch(456, 4, cfg, point_motion=True).to(dev)
        mha = search.cross
        with torch.no_grad():
            mha.in_proj_bias.normal_()
        dm, k = cfg.search_dim, cfg.search_knn
        q, tok = torch.randn(batch, 456, dm, device=dev), torch.randn(batch, 456, k, dm, device=dev)
        grad = torch.randn(batch, 456, dm, device=dev)
        ours, ref_out = timed(search.attend, q, tok, grad, args.repeats, sync)
        proj, _ = timed(functools.partial(tokens_projected, mha), q, tok, grad, args.repeats, sync)
        mod, mod_out = timed(functools.partial(module, mha), q, tok, grad, args.repeats, sync)
        diff = max(float((a - b).abs().max()) for a, b in zip(ref_out, mod_out))
        shapes = f"{name} ({batch}, 456, {k}, {dm}, {cfg.search_heads})"
        print(f"{shapes:<26} {ours:>8.2f} {proj:>17.2f} {mod:>8.2f} {proj / ours:>13.2f}x {mod / ours:>12.2f}x "
              f"{diff:>9.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
