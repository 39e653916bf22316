"""Flow2Tactile (paper §III-C): a shortcut flow model f(t-1 -> t) and a transformer search T_s(K(t), f).

The flow model generates the motion of every point of P(t-1) conditioned on both clouds:
a per-point network over a flow embedding (offsets from each point of P(t-1) to its k
nearest points of P(t), max-pooled), a per-point feature and a global feature. Its
flow-matching part is scored with the paper's Chamfer loss CD(P(t), P(t-1) + f) and,
optionally, the supervised loss on the dataset's GT flow; the self-consistency part is
the shortcut MSE. The search module gathers the k points nearest each keypoint and
cross-attends from a per-keypoint query to them; it is trained with the tactile labels on
the GT flow for part of each batch and on the model's own one-step flow (detached) for the
rest (``search_on_predicted``), so it learns on the flow it meets at inference. With
``keypoint_motion`` every token also carries the keypoint's own motion K(t) - K(t-1)
(known from the joint states) and, for Flow2Tactile, the gathered point's flow relative to
it: points of the keypoint's own link move with it, other bodies generally do not. The
PC->Tactile baseline is the same module on the two raw clouds (points tagged by frame, no
flow, so only the keypoint motion), trained jointly on the same batches. With
``rigid_object_flow`` a segmentation network (trained on the store's ``point_segment``) picks out
the object's points, whose predicted flow is replaced by one rigid motion refined by ICP.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .config import Flow2TactileConfig, GenerativeConfig
from .generative import Targets, alphas_cumprod, sample
from .layers import Linear, TimeEmbedding, broadcast_linear, gather, knn, max_pool, mlp, nearest, pool_max
from .metrics import best_f1_threshold, contact_metrics
from .normalize import MinMaxNormalizer
from .rigid import displacement, rigid_fit, rigid_icp

#: contact prediction sources: vision-only (predicted flow), search on GT flow (oracle), PC->Tactile
SOURCES = ("flow", "gt_flow", "pc")
#: window keys of the nearest-neighbour indices that depend on a window's data alone
#: (``Flow2Tactile.neighbours``; cached once per window by :func:`cache_neighbours`):
#: ``nn_flow`` (Np, flow_knn) of P(t) around each point of P(t-1); ``nn_keypoints`` (2, Np, 4) of
#: K(t-1) / K(t) around each point of P(t-1) / P(t); ``nn_pc`` (K, search_knn) of P(t-1) u P(t) around
#: each keypoint of K(t); ``nn_search_gt`` (K, search_knn) of the search's cloud with the GT flow
#: (:meth:`Flow2Tactile.search_cloud`) around each keypoint
NEIGHBOUR_KEYS = ("nn_flow", "nn_keypoints", "nn_pc", "nn_search_gt")


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric Chamfer distance (B,) of ``a (B, N, 3)`` and ``b (B, M, 3)``: mean squared nearest
    distance a->b plus b->a.

    The nearest pairs are found without gradient (:func:`nearest`: a k-d tree on a CPU) and only their
    distances carry it: the gradient of a minimum is that of its argmin, and the backward pass of the
    whole (B, N, M) distance matrix (most of a CPU training step's backward) is spared.
    """
    a_to_b, b_to_a = nearest(a, b), nearest(b, a)  # (B, N, 1), (B, M, 1)
    near_b = gather(b, a_to_b)[:, :, 0]
    near_a = gather(a, b_to_a)[:, :, 0]
    return (a - near_b).pow(2).sum(-1).mean(1) + (b - near_a).pow(2).sum(-1).mean(1)


class FlowNet(nn.Module):
    """Per-point velocity network of the flow shortcut model: ``(B, Np, 3)`` in normalised flow units.

    With ``flow_keypoints`` each point of P(t-1) also sees its ``KIN_KNN`` nearest keypoints of
    K(t-1) (offsets and their motion K(t) - K(t-1), max-pooled) and, as a direct input of the
    head, their inverse-distance weighted motion: the hand's surface moves with its keypoints,
    which the robot knows from its joint states.
    """

    #: keypoints of K(t-1) near each point whose motion conditions its flow (``flow_keypoints``)
    KIN_KNN = 4

    def __init__(self, cfg: Flow2TactileConfig):
        super().__init__()
        w, h = cfg.flow_width, cfg.input_hidden
        self.k = cfg.flow_knn
        norm = cfg.input_norm
        self.local = mlp([7, h, w], norm, last_act=True)
        self.point = mlp([3, h, w], norm, last_act=True)
        self.glob = mlp([5, h, w], norm, last_act=True)
        self.kin = mlp([7, h, w], norm, last_act=True) if cfg.flow_keypoints else None
        self.time = TimeEmbedding(cfg.embed_dim)
        kin_dim = (w + 3) if cfg.flow_keypoints else 0
        self.head = mlp([3 + 3 * w + kin_dim + self.time.out_dim, w, w, 3])

    def condition(self, p_m: torch.Tensor, point_scale: torch.Tensor, flow_scale: torch.Tensor,
                  kp_m: torch.Tensor | None = None,
                  normalize_flow: Callable[[torch.Tensor], torch.Tensor] | None = None,
                  flow_idx: torch.Tensor | None = None, kin_idx: torch.Tensor | None = None) -> tuple:
        """Features of ``p_m (B, 2, Np, 3)`` m (P(t-1), P(t)) and, with ``flow_keypoints``, of
        ``kp_m (B, 2, K, 3)`` m (K(t-1), K(t)); ``normalize_flow`` maps a flow in m to model units.
        ``flow_idx (B, Np, flow_knn)`` and ``kin_idx (B, Np, >= KIN_KNN)``, the neighbours of
        :meth:`neighbours`, are computed here unless given (cached by the dataset).

        Returns per-point features (B, Np, C) and the global one (B, w).
        """
        p0, p1 = p_m[:, 0], p_m[:, 1]
        if flow_idx is None:
            flow_idx = knn(p0, p1, self.k)
        off = gather(p1, flow_idx) - p0[:, :, None]  # (B, Np, k, 3) m
        local_in = torch.cat([off * point_scale, (off * flow_scale).clamp(-4, 4),
                              off.norm(dim=-1, keepdim=True) * point_scale.mean()], dim=-1)
        per_point = [max_pool(self.local, local_in, 2)]
        pn = p_m * point_scale
        pn = pn - pn.mean(dim=(1, 2), keepdim=True)
        per_point.append(self.point(pn[:, 0]))
        tags = torch.zeros(*pn.shape[:3], 2, device=pn.device)
        tags[:, 0, :, 0] = 1.0
        tags[:, 1, :, 1] = 1.0
        glob = max_pool(self.glob, torch.cat([pn, tags], dim=-1).flatten(1, 2), 1)
        if self.kin is not None:
            if kp_m is None or normalize_flow is None:
                raise ValueError("flow2tactile.flow_keypoints needs the keypoints K(t-1), K(t) and the flow normaliser")
            kp0 = kp_m[:, 0]
            idx = knn(p0, kp0, self.KIN_KNN) if kin_idx is None else kin_idx[..., :self.KIN_KNN]
            kp_off = gather(kp0, idx) - p0[:, :, None]  # (B, Np, KIN_KNN, 3) m
            kp_move = gather(kp_m[:, 1] - kp0, idx)  # (B, Np, KIN_KNN, 3) m
            dist = kp_off.norm(dim=-1, keepdim=True)
            per_point.append(max_pool(self.kin, torch.cat([kp_off * point_scale, dist * point_scale.mean(),
                                                           (kp_move * flow_scale).clamp(-4, 4)], -1), 2))
            w = 1.0 / (dist + 1e-3)  # inverse distance, softened at 1 mm
            per_point.append(normalize_flow((w * kp_move).sum(2) / w.sum(2)).clamp(-4, 4))
        return torch.cat(per_point, -1), glob

    def forward(self, x: torch.Tensor, t: torch.Tensor, d: torch.Tensor, cond: tuple) -> torch.Tensor:
        per_point, glob = cond
        h = broadcast_linear(self.head[0], torch.cat([x, per_point], dim=-1), torch.cat([glob, self.time(t, d)], dim=-1))
        return self.head[1:](h)


class ObjectMotion(nn.Module):
    """Motion of the scene's moving body at each keypoint, from the flow (``search_object_motion``).

    A per-point score (from the point's place, its flow and its distance to the nearest
    keypoint) weights an affine fit f(p) ~ A p + b of the flow of P(t-1); the fit, evaluated at
    K(t-1), is the motion the body the weights pick out would give the keypoint. With
    ``rigid_object_flow`` the weights are the segmentation's object probabilities and the fit is
    rigid (:func:`rigid_fit`). A keypoint in sticking contact moves with the object it touches, one
    out of contact generally does not; the fit reaches keypoints whose contact faces the camera
    cannot see. Two raw clouds without
    correspondences cannot give this, so PC->Tactile has no counterpart.
    """

    #: ridge added to the fit's normal equations (in units of the weighted point count)
    RIDGE = 1e-4

    def __init__(self, cfg: Flow2TactileConfig):
        super().__init__()
        self.radius = cfg.search_radius
        self.score = None if cfg.rigid_object_flow else mlp([7, 32, 32, 1])

    def forward(self, p0_m: torch.Tensor, flow_m: torch.Tensor, kp0_m: torch.Tensor, kp_motion_m: torch.Tensor,
                flow_scale: torch.Tensor, object_w: torch.Tensor | None = None) -> torch.Tensor:
        """p0_m (B, N, 3) m and its flow (B, N, 3) m, K(t-1) (B, K, 3) m and the keypoints' motion
        (B, K, 3) m; ``object_w (B, N)`` the object probabilities (rigid fit) -> features (B, K, 4):
        the fitted motion at each keypoint minus its own motion, in flow units (metres times the flow
        scale), and that difference's length."""
        kp_motion_u = kp_motion_m * flow_scale
        if self.score is None:
            if object_w is None:
                raise ValueError("ObjectMotion with rigid_object_flow needs the object probabilities")
            rot, t = rigid_fit(p0_m, p0_m + flow_m, object_w)
            rel = (displacement(kp0_m, rot, t) * flow_scale - kp_motion_u).clamp(-4, 4)
            return torch.cat([rel, rel.norm(dim=-1, keepdim=True)], -1)
        flow_u = flow_m * flow_scale
        centre = kp0_m.mean(1, keepdim=True)
        q = (p0_m - centre) / self.radius
        d_kp = torch.cdist(p0_m, kp0_m).amin(-1, keepdim=True) / self.radius
        w = torch.sigmoid(self.score(torch.cat([q, flow_u.clamp(-4, 4), d_kp], -1)))  # (B, N, 1)
        x = F.pad(q, (0, 1), value=1.0)  # (B, N, 4) homogeneous
        with torch.autocast(x.device.type, enabled=False):  # the normal equations in float32 (bf16 autocast)
            w, flow_u = w.float(), flow_u.float()
            normal = x.transpose(1, 2) @ (w * x)
            normal = normal + self.RIDGE * w.sum(1, keepdim=True) * torch.eye(4, device=x.device)
            coef = torch.linalg.solve_ex(normal, x.transpose(1, 2) @ (w * flow_u))[0]  # (B, 4, 3); no host sync
            at_kp = F.pad((kp0_m - centre) / self.radius, (0, 1), value=1.0) @ coef  # (B, K, 3)
        rel = (at_kp - kp_motion_u).clamp(-4, 4)
        return torch.cat([rel, rel.norm(dim=-1, keepdim=True)], -1)


class ObjectSegment(nn.Module):
    """Per-point logit that a point of a cloud is the manipulated object's (``rigid_object_flow``).

    Each point sees its place relative to the keypoints' centroid and its offsets to its
    ``KP_KNN`` nearest keypoints (the hand's surface, known from the joint states); a max-pooled
    feature of the whole cloud tells where the rest of the scene is. Trained with BCE on the
    store's ``point_segment == 0``.
    """

    KP_KNN = 4

    def __init__(self, cfg: Flow2TactileConfig):
        super().__init__()
        self.radius = cfg.search_radius
        width = cfg.input_hidden
        self.local = mlp([3 + 4 * self.KP_KNN, width, width], cfg.input_norm, last_act=True)
        self.head = mlp([2 * width, width, 1])

    def forward(self, p_m: torch.Tensor, kp_m: torch.Tensor, point_scale: torch.Tensor,
                idx: torch.Tensor | None = None) -> torch.Tensor:
        """Cloud ``p_m (B, N, 3)`` m with its frame's keypoints ``kp_m (B, K, 3)`` m -> logits (B, N);
        ``idx (B, N, >= KP_KNN)``: the nearest keypoints of each point, if already known."""
        q = (p_m - kp_m.mean(1, keepdim=True)) * point_scale
        idx = knn(p_m, kp_m, self.KP_KNN) if idx is None else idx[..., :self.KP_KNN]
        off = (gather(kp_m, idx) - p_m[:, :, None]) / self.radius  # (B, N, k, 3)
        h = self.local(torch.cat([q, off.flatten(2), off.norm(dim=-1)], -1))
        return self.head[1:](broadcast_linear(self.head[0], h, pool_max(h, 1))).squeeze(-1)


class TactileSearch(nn.Module):
    """T_s: per-keypoint contact logits from the points near each keypoint.

    Each keypoint gathers its ``search_knn`` nearest points; tokens embed the offset
    (in units of ``search_radius``), its length and the point features (the flow, or a
    frame tag for PC->Tactile), plus, with ``motion_dim`` > 0, the keypoint's motion and
    (``point_motion``) each point's motion relative to it. A learned per-keypoint query
    plus the max-pooled tokens (plus, with ``search_global``, a max-pooled feature of the
    whole cloud and the keypoint's offset from the keypoints' centroid) cross-attends to
    them, then ``search_layers`` self-attention layers mix keypoints (attending to every
    ``search_mix_stride``-th one).
    """

    def __init__(self, n_keypoints: int, feat_dim: int, cfg: Flow2TactileConfig, point_motion: bool,
                 query_dim: int = 0):
        super().__init__()
        dm = cfg.search_dim
        self.k, self.radius = cfg.search_knn, cfg.search_radius
        self.point_motion = point_motion and cfg.keypoint_motion
        motion_dim = 3 * (int(cfg.keypoint_motion) + int(self.point_motion))
        self.query = nn.Parameter(torch.randn(n_keypoints, dm) * 0.02)
        self.token = mlp([4 + feat_dim + motion_dim, dm, dm], cfg.input_norm, last_act=True)
        self.scene = mlp([3 + feat_dim, dm, dm], cfg.input_norm, last_act=True) if cfg.search_global else None
        self.place = mlp([3, dm, dm]) if cfg.search_global else None
        self.query_in = mlp([query_dim, dm, dm]) if query_dim else None
        self.cross = nn.MultiheadAttention(dm, cfg.search_heads, batch_first=True)
        self.norm1 = nn.LayerNorm(dm)
        self.ffn = nn.Sequential(Linear(dm, 2 * dm), nn.GELU(), Linear(2 * dm, dm))
        self.norm2 = nn.LayerNorm(dm)
        self.mix_stride = cfg.search_mix_stride
        self.mix = nn.ModuleList(
            nn.TransformerEncoderLayer(dm, cfg.search_heads, 2 * dm, dropout=0.0, batch_first=True, norm_first=True)
            for _ in range(cfg.search_layers))
        self.head = nn.Linear(dm, 1)

    def attend(self, q: torch.Tensor, tok: torch.Tensor) -> torch.Tensor:
        """``self.cross``'s multi-head attention from each keypoint's single query ``q (B, K, D)`` to
        its ``tok (B, K, k, D)`` -> (B, K, D), written out: with one query per sequence, nn.MultiheadAttention
        spends most of its time reshaping B * K tiny sequences (3x slower forward and backward on a CPU).

        The key and value projections act on the K queries, not the K * k tokens: head h's logit
        q_h . (W_kh x + b_kh) is (W_kh^T q_h) . x + q_h . b_kh, and its output sum_n a_n (W_vh x_n + b_vh) is
        W_vh (sum_n a_n x_n) + b_vh, the weights a_n summing to 1. The same function to float rounding; forward
        and backward 1.2 to 1.8x faster on a CPU at the ``paper`` widths, level at ``tiny``'s
        (``benchmarks/search_attention.py``)."""
        mha = self.cross
        heads, dim = mha.num_heads, q.shape[-1]
        dh = dim // heads
        w_q, w_k, w_v = mha.in_proj_weight.chunk(3)
        b_q, b_k, b_v = mha.in_proj_bias.chunk(3)
        qh = F.linear(q, w_q, b_q).unflatten(-1, (heads, dh)) * dh ** -0.5  # (B, K, h, dh), scaled
        qk = torch.einsum("bkhd,hdc->bkhc", qh, w_k.view(heads, dh, dim))  # (B, K, h, D)
        shift = (qh * b_k.view(heads, dh)).sum(-1)[:, :, None]  # (B, K, 1, h)
        if heads == 1:  # a product and a sum: on a CPU faster than B * K matrix-vector products
            att = ((tok * qk).sum(-1, keepdim=True) + shift).softmax(2)  # (B, K, k, 1)
            mixed = (att * tok).sum(2, keepdim=True)  # (B, K, 1, D)
        else:
            att = (tok @ qk.transpose(-1, -2) + shift).softmax(2)  # (B, K, k, h)
            mixed = att.transpose(-1, -2) @ tok  # (B, K, h, D)
        out = torch.einsum("bkhc,hdc->bkhd", mixed, w_v.view(heads, dh, dim)) + b_v.view(heads, dh)
        return mha.out_proj(out.flatten(-2))

    def forward(self, keypoints: torch.Tensor, points: torch.Tensor, feats: torch.Tensor,
                kp_motion: torch.Tensor | None = None, motion: torch.Tensor | None = None,
                query_feats: torch.Tensor | None = None, idx: torch.Tensor | None = None) -> torch.Tensor:
        """keypoints (B, K, 3) m, points (B, N, 3) m, feats (B, N, F) -> logits (B, K).

        ``kp_motion`` (B, K, 3) and ``motion`` (B, N, 3), in normalised flow units, are the
        keypoints' and the points' motion (t-1 -> t); ``query_feats`` (B, K, Q) are added to each
        keypoint's query; each is used when the module was built for it. ``idx (B, K, search_knn)``:
        the points nearest each keypoint, if already known (``knn(keypoints, points, search_knn)``).
        """
        if idx is None:
            idx = knn(keypoints, points, self.k)
        rel = (gather(points, idx) - keypoints[:, :, None]) / self.radius
        parts = [rel, rel.norm(dim=-1, keepdim=True), gather(feats, idx)]
        if kp_motion is not None:
            parts.append(kp_motion[:, :, None].expand(-1, -1, self.k, -1))
            if self.point_motion:
                parts.append((gather(motion, idx) - kp_motion[:, :, None]).clamp(-4, 4))
        tok = self.token(torch.cat(parts, dim=-1))
        q = self.query[None] + pool_max(tok, 2)
        if self.scene is not None:  # contacts are mostly occluded: the object's pose, from the whole cloud
            centre = keypoints.mean(1, keepdim=True)
            q = q + pool_max(self.scene(torch.cat([(points - centre) / self.radius, feats], -1)), 1, keepdim=True)
            q = q + self.place((keypoints - centre) / self.radius)
        if self.query_in is not None:
            q = q + self.query_in(query_feats)
        h = self.norm1(q + self.attend(q, tok))
        h = self.norm2(h + self.ffn(h))
        for layer in self.mix:
            h = layer(h) if self.mix_stride == 1 else self.mix_strided(layer, h)
        return self.head(h).squeeze(-1)

    def mix_strided(self, layer: nn.TransformerEncoderLayer, h: torch.Tensor) -> torch.Tensor:
        """``layer`` (pre-norm, ReLU, no dropout) on ``h (B, K, D)`` with every ``mix_stride``-th keypoint's
        token as the keys and values of its self-attention."""
        x = layer.norm1(h)
        kv = x[:, ::self.mix_stride]
        h = h + layer.self_attn(x, kv, kv, need_weights=False)[0]
        return h + layer.linear2(F.relu(layer.linear1(layer.norm2(h))))


class Flow2Tactile(nn.Module):
    """Flow model + search module (+ the jointly trained PC->Tactile baseline).

    dims: ``n_keypoints`` K, ``n_points`` Np.
    """

    #: the submodules ``train.compile`` compiles: pure torch, no Warp launches (``object_motion``'s rigid fit has)
    COMPILED_PARTS = ("flow", "search", "pc_search", "segment")

    def __init__(self, cfg: Flow2TactileConfig, gen: GenerativeConfig, dims: dict[str, int],
                 normalizer: MinMaxNormalizer):
        super().__init__()
        self.cfg, self.gen, self.dims, self.normalizer = cfg, gen, dict(dims), normalizer
        self.flow = FlowNet(cfg)
        feat_dim = 3 + int(cfg.rigid_object_flow) + int(cfg.search_current_cloud)
        self.search = TactileSearch(dims["n_keypoints"], feat_dim, cfg, point_motion=True,
                                    query_dim=4 if cfg.search_object_motion else 0)
        self.object_motion = ObjectMotion(cfg) if cfg.search_object_motion else None
        self.segment = ObjectSegment(cfg) if cfg.rigid_object_flow else None
        self.pc_search = TactileSearch(dims["n_keypoints"], 2, cfg, point_motion=False)
        #: decision threshold per prediction source; load_run replaces them by the run's calibration
        self.thresholds = {src: cfg.threshold for src in SOURCES}
        self.calibrated = False

    # --- data -------------------------------------------------------------------------
    def preprocess(self, batch: dict[str, torch.Tensor], device: torch.device | str | None = None) -> dict[str, Any]:
        dev = device or next(self.parameters()).device
        kp = batch["keypoints"].to(dev)  # (B, 2, K, 3): K(t-1), K(t)
        nb: dict[str, Any] = {"p_m": batch["point_cloud"].to(dev), "keypoints": kp[:, 1]}
        if self.cfg.flow_keypoints or self.cfg.search_object_motion or self.cfg.rigid_object_flow:
            nb["kp_m"] = kp
        if self.cfg.keypoint_motion:
            nb["kp_motion"] = ((kp[:, 1] - kp[:, 0]) * self.normalizer.scale("point_flow", dev)).clamp(-4, 4)
        if "flow" in batch:
            nb["flow"] = self.normalizer.normalize("point_flow", batch["flow"].to(dev))
        if "tactile" in batch:
            nb["tactile"] = batch["tactile"][:, 1].to(dev)
        if "segment" in batch:
            nb["is_object"] = (batch["segment"] == 0).float().to(dev)  # (B, 2, Np)
        for key in NEIGHBOUR_KEYS:  # cached by the dataset (``cache_neighbours``), as int16 where they fit
            if key in batch:
                nb[key] = batch[key].to(dev).long()
        return nb

    @torch.no_grad()
    def neighbours(self, nb: dict[str, Any]) -> dict[str, torch.Tensor]:
        """The nearest-neighbour indices of a preprocessed batch that depend on its data alone (see
        :data:`NEIGHBOUR_KEYS`), exactly as the forward passes compute them without a cache."""
        p0, p1 = nb["p_m"][:, 0], nb["p_m"][:, 1]
        kp1 = nb["keypoints"]
        out = {"nn_flow": knn(p0, p1, self.flow.k),
               "nn_pc": knn(kp1, nb["p_m"].flatten(1, 2), self.pc_search.k)}
        if self.cfg.flow_keypoints or self.segment is not None:
            kp = nb["kp_m"]
            k = max(FlowNet.KIN_KNN, ObjectSegment.KP_KNN)
            out["nn_keypoints"] = torch.stack([knn(p0, kp[:, 0], k), knn(p1, kp[:, 1], k)], 1)
        if "flow" in nb:
            gt_m = self.normalizer.unnormalize("point_flow", nb["flow"])
            out["nn_search_gt"] = knn(kp1, self.search_cloud(nb["p_m"], gt_m), self.search.k)
        return out

    def _scales(self, dev: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        return self.normalizer.scale("point_cloud", dev), self.normalizer.scale("point_flow", dev)

    # --- generative interface ---------------------------------------------------------
    def target(self, nb: dict[str, Any]) -> torch.Tensor:
        return nb["flow"]

    def condition(self, nb: dict[str, Any]) -> tuple:
        kin_idx = nb["nn_keypoints"][:, 0] if "nn_keypoints" in nb else None
        return self.flow.condition(nb["p_m"], *self._scales(nb["p_m"].device), nb.get("kp_m"),
                                   lambda f: self.normalizer.normalize("point_flow", f), nb.get("nn_flow"), kin_idx)

    def velocity(self, x: torch.Tensor, t: torch.Tensor, d: torch.Tensor, cond: tuple) -> torch.Tensor:
        return self.flow(x, t, d, cond)

    # --- tactile ----------------------------------------------------------------------
    def object_logits(self, nb: dict[str, Any]) -> torch.Tensor:
        """Object segmentation logits (B, 2, Np) of P(t-1), P(t) (``rigid_object_flow``), kept in ``nb``."""
        if "object_logits" not in nb:
            p, kp = nb["p_m"], nb["kp_m"]
            idx = nb["nn_keypoints"].flatten(0, 1) if "nn_keypoints" in nb else None
            logits = self.segment(p.flatten(0, 1), kp.flatten(0, 1), self.normalizer.scale("point_cloud", p.device), idx)
            nb["object_logits"] = logits.view(p.shape[:3])
        return nb["object_logits"]

    def object_probability(self, nb: dict[str, Any]) -> torch.Tensor:
        """Detached object probabilities (B, 2, Np) of P(t-1), P(t): the segmentation is trained by its
        own loss only, not through the fits and the search that read it."""
        return torch.sigmoid(self.object_logits(nb)).detach()

    def refine_flow(self, nb: dict[str, Any], flow_n: torch.Tensor) -> torch.Tensor:
        """With ``rigid_object_flow``, the normalised flow ``(B, Np, 3)`` whose object points move as one
        rigid body (ICP from P(t-1) to P(t), from the flow's own fit), blended by the object
        probability; otherwise ``flow_n`` unchanged."""
        if self.segment is None:
            return flow_n
        w = self.object_probability(nb)
        p0, p1 = nb["p_m"][:, 0], nb["p_m"][:, 1]
        flow_m = self.normalizer.unnormalize("point_flow", flow_n)
        rot, t = rigid_icp(p0, p1, w[:, 0], w[:, 1], flow_m, self.cfg.rigid_icp_iters)
        rigid = displacement(p0, rot, t)
        w0 = w[:, 0, :, None]
        return self.normalizer.normalize("point_flow", w0 * rigid + (1.0 - w0) * flow_m)

    def search_cloud(self, p_m: torch.Tensor, flow_m: torch.Tensor) -> torch.Tensor:
        """The points (B, N', 3) m the search gathers from, given ``p_m (B, 2, Np, 3)`` m (P(t-1), P(t)) and
        a flow ``flow_m (B, Np, 3)`` m of P(t-1): P(t-1) moved by it, then, with ``search_current_cloud``,
        the raw P(t)."""
        moved = p_m[:, 0] + flow_m
        return torch.cat([moved, p_m[:, 1]], 1) if self.cfg.search_current_cloud else moved

    def search_logits(self, nb: dict[str, Any], flow_n: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
        """Flow2Tactile logits (B, K) from a normalised flow of the points of P(t-1); ``idx (B, K, search_knn)``:
        the points of :meth:`search_cloud` nearest each keypoint, if already known (``nn_search_gt`` for the
        GT flow)."""
        flow_m = self.normalizer.unnormalize("point_flow", flow_n)
        scale = self.normalizer.scale("point_flow", flow_m.device)
        motion = flow_m * scale  # same units as kp_motion
        w = self.object_probability(nb) if self.segment is not None else None  # (B, 2, Np)
        query = None
        if self.object_motion is not None:
            kp = nb["kp_m"]
            query = self.object_motion(nb["p_m"][:, 0], flow_m, kp[:, 0], kp[:, 1] - kp[:, 0], scale,
                                       None if w is None else w[:, 0])
        feats = flow_n if w is None else torch.cat([flow_n, w[:, 0, :, None]], -1)
        if self.cfg.search_current_cloud:  # plus the raw P(t), tagged: exact geometry, motion unknown (0)
            p1 = nb["p_m"][:, 1]
            current = torch.zeros_like(feats)
            if w is not None:
                current[..., 3] = w[:, 1]
            feats = torch.cat([F.pad(feats, (0, 1)), F.pad(current, (0, 1), value=1.0)], 1)
            motion = torch.cat([motion, torch.zeros_like(p1)], 1)
        return self.search(nb["keypoints"], self.search_cloud(nb["p_m"], flow_m), feats, nb.get("kp_motion"), motion,
                           query, idx)

    def pc_logits(self, nb: dict[str, Any]) -> torch.Tensor:
        """PC->Tactile baseline logits (B, K) from the two raw clouds."""
        p = nb["p_m"]
        b, _, n, _ = p.shape
        tags = torch.zeros(b, 2, n, 2, device=p.device)
        tags[:, 0, :, 0] = 1.0
        tags[:, 1, :, 1] = 1.0
        return self.pc_search(nb["keypoints"], p.flatten(1, 2), tags.flatten(1, 2), nb.get("kp_motion"),
                              idx=nb.get("nn_pc"))

    def _tactile_loss(self, logits: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        if self.cfg.tactile_loss == "bce":
            pos = torch.full((), self.cfg.pos_weight, dtype=logits.dtype, device=logits.device)  # no host copy: capturable
            return F.binary_cross_entropy_with_logits(logits, label, pos_weight=pos)
        return F.mse_loss(torch.sigmoid(logits), label)

    # --- training / inference ---------------------------------------------------------
    def _clean_estimate(self, targets: Targets, v: torch.Tensor) -> torch.Tensor:
        tb = targets.t.view(-1, 1, 1)
        if self.gen.objective == "ddim":
            ab = alphas_cumprod(self.gen.ddim_train_steps, v.device)[
                (targets.t * self.gen.ddim_train_steps).round().long()].view(-1, 1, 1)
            return (targets.x_t - (1 - ab).sqrt() * v) / ab.sqrt()
        return targets.x_t + (1 - tb) * v

    def compute_loss(self, nb: dict[str, Any], targets: Targets) -> dict[str, torch.Tensor]:
        """Flow: epe_weight * FM-MSE + chamfer_weight * CD on the FM rows + SC-MSE; tactile: search + PC baseline."""
        cfg = self.cfg
        cond = self.condition(nb)
        v = self.velocity(targets.x_t, targets.t, targets.d, cond)
        err = (v - targets.v_target).pow(2).flatten(1).mean(1)
        k = targets.n_bootstrap
        fm = slice(k, None)
        flow_hat = self.normalizer.unnormalize("point_flow", self._clean_estimate(targets, v)[fm])
        pn = self.normalizer.normalize("point_cloud", nb["p_m"][fm])
        moved = self.normalizer.normalize("point_cloud", nb["p_m"][fm, 0] + flow_hat)
        cd = chamfer(pn[:, 1], moved).mean()
        out = {"loss_fm": err[fm].mean(), "loss_cd": cd}
        loss = cfg.epe_weight * out["loss_fm"] + cfg.chamfer_weight * cd
        if k:
            out["loss_sc"] = err[:k].mean()
            loss = loss + out["loss_sc"]
        if self.segment is not None:  # before any no-grad use caches the logits
            if "is_object" not in nb:
                raise ValueError("flow2tactile.rigid_object_flow trains on the store's 'data/point_segment', "
                                 "which this batch lacks")
            out["loss_segment"] = F.binary_cross_entropy_with_logits(self.object_logits(nb), nb["is_object"])
            loss = loss + cfg.segment_weight * out["loss_segment"]
        search_flow, search_idx = nb["flow"], nb.get("nn_search_gt")
        n_pred = int(round(cfg.search_on_predicted * search_flow.shape[0]))
        if n_pred:
            with torch.no_grad():
                x0 = targets.x0[-n_pred:] if cfg.flow_start == "noise" else torch.zeros_like(targets.x0[-n_pred:])
                pred = sample(self, tuple(c[-n_pred:].detach() for c in cond), search_flow[-n_pred:].shape,
                              self.gen, device=v.device, x0=x0)
                if self.segment is not None:
                    tail = {k: nb[k][-n_pred:] for k in ("p_m", "kp_m", "object_logits")}
                    pred = self.refine_flow(tail, pred)
            search_flow = torch.cat([search_flow[:-n_pred], pred])
            if search_idx is not None:  # the GT rows' neighbours are cached, the predicted rows' are not
                cloud = self.search_cloud(nb["p_m"][-n_pred:], self.normalizer.unnormalize("point_flow", pred))
                search_idx = torch.cat([search_idx[:-n_pred], knn(nb["keypoints"][-n_pred:], cloud, self.search.k)])
        out["loss_tactile"] = self._tactile_loss(self.search_logits(nb, search_flow, search_idx), nb["tactile"])
        out["loss_pc_tactile"] = self._tactile_loss(self.pc_logits(nb), nb["tactile"])
        out["loss"] = loss + cfg.tactile_weight * (out["loss_tactile"] + out["loss_pc_tactile"])
        return out

    @torch.no_grad()
    def predict_flow(self, nb: dict[str, Any], generator: torch.Generator | None = None,
                     steps: int | None = None) -> torch.Tensor:
        """Sampled flow (B, Np, 3) in normalised units (one step by default), from ``cfg.flow_start``;
        with ``rigid_object_flow``, its object points refined to one rigid motion."""
        p = nb["p_m"]
        shape = (p.shape[0], p.shape[2], 3)
        flow_n = sample(self, self.condition(nb), shape, self.gen, device=p.device, steps=steps,
                        x0=self.flow_x0(shape, generator, p.device))
        return self.refine_flow(nb, flow_n)

    def flow_x0(self, shape: tuple[int, ...], generator: torch.Generator | None = None,
                device: torch.device | str = "cpu") -> torch.Tensor:
        """The flow sample's start (see ``Flow2TactileConfig.flow_start``): zeros or a normal draw."""
        if self.cfg.flow_start == "mean":
            return torch.zeros(shape, device=device)
        return torch.randn(shape, generator=generator, device=device)

    @torch.no_grad()
    def predict_tactile(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                        source: str = "flow") -> torch.Tensor:
        """Contact probability (B, K): ``flow`` (vision-only, predicted flow), ``gt_flow`` or ``pc``."""
        nb = self.preprocess(batch)
        if source == "pc":
            logits = self.pc_logits(nb)
        elif source == "gt_flow":
            logits = self.search_logits(nb, nb["flow"])
        else:
            logits = self.search_logits(nb, self.predict_flow(nb, generator))
        return torch.sigmoid(logits)

    @torch.no_grad()
    def validate(self, batch: dict[str, torch.Tensor], generator: torch.Generator) -> dict[str, float]:
        """Contact metrics of the vision-only prediction and the flow end-point error (mm)."""
        nb = self.preprocess(batch)
        flow_n = self.predict_flow(nb, generator)
        prob = torch.sigmoid(self.search_logits(nb, flow_n))
        m = contact_metrics(prob > self.thresholds["flow"], nb["tactile"] > 0.5)
        err = self.normalizer.unnormalize("point_flow", flow_n) - batch["flow"].to(flow_n.device)
        out = {"f1": m["f1"], "accuracy": m["accuracy"], "flow_epe_mm": float(err.norm(dim=-1).mean() * 1e3)}
        if "is_object" in nb:
            obj = nb["is_object"][:, 0] > 0.5
            out["object_flow_epe_mm"] = float(err.norm(dim=-1)[obj].mean() * 1e3) if obj.any() else float("nan")
            if self.segment is not None:
                out["segment_accuracy"] = float(((self.object_logits(nb) > 0) == (nb["is_object"] > 0.5)).float().mean())
        return out


@torch.no_grad()
def contact_probabilities(model: Flow2Tactile, ds: Any, batch_size: int = 64,
                          generator: torch.Generator | None = None,
                          idx: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """The windows ``idx`` (default: all) of ``ds`` (a WindowDataset): contact probabilities (N, K) per
    :data:`SOURCES`, ``gt`` (N, K) bool, ``keypoints`` K(t) (N, K, 3), the flow end-point error ``epe`` (N,) m
    and, for reference, that of predicting no motion, ``epe_zero`` (N,) m, on the CPU; where ``ds`` holds
    ``point_segment``, also both over the object's points alone, ``epe_object`` and ``epe_zero_object``
    (N,) m (NaN for a window without object points)."""
    idx = np.arange(len(ds)) if idx is None else np.asarray(idx)
    keys = (*SOURCES, "gt", "keypoints", "epe", "epe_zero", "epe_object", "epe_zero_object")
    out: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    for s in range(0, len(idx), batch_size):
        batch = ds.batch(idx[s:s + batch_size])
        nb = model.preprocess(batch)
        flow_n = model.predict_flow(nb, generator)
        out["flow"].append(torch.sigmoid(model.search_logits(nb, flow_n)).cpu())
        out["gt_flow"].append(torch.sigmoid(model.search_logits(nb, nb["flow"], nb.get("nn_search_gt"))).cpu())
        out["pc"].append(torch.sigmoid(model.pc_logits(nb)).cpu())
        err = (model.normalizer.unnormalize("point_flow", flow_n).cpu() - batch["flow"]).norm(dim=-1)  # (B, Np) m
        zero = batch["flow"].norm(dim=-1)
        out["epe"].append(err.mean(dim=1))
        out["epe_zero"].append(zero.mean(dim=1))
        if "segment" in batch:
            obj = (batch["segment"][:, 0] == 0).float()
            out["epe_object"].append((err * obj).sum(1) / obj.sum(1))  # 0 / 0 = NaN without object points
            out["epe_zero_object"].append((zero * obj).sum(1) / obj.sum(1))
        out["gt"].append(batch["tactile"][:, 1] > 0.5)
        out["keypoints"].append(batch["keypoints"][:, 1])
    return {k: torch.cat(v) for k, v in out.items() if v}


def cache_neighbours(model: Flow2Tactile, ds: Any) -> None:
    """Let ``ds`` (a WindowDataset) keep :meth:`Flow2Tactile.neighbours` of each window from the first
    batch that holds it, so later batches carry them instead of searching anew
    (``flow2tactile.cache_neighbours``). They depend on the clouds, keypoints, GT flow and the model's
    ``k`` alone, not on its weights. Stored as int16 where the indices fit."""
    dtype = np.int16 if 2 * model.dims["n_points"] < 2**15 else np.int32

    @torch.no_grad()
    def neighbours(batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        return {k: v.cpu().numpy().astype(dtype) for k, v in model.neighbours(model.preprocess(batch)).items()}

    ds.cache_with(neighbours)


def calibrate_thresholds(model: Flow2Tactile, ds: Any, batch_size: int = 64,
                         generator: torch.Generator | None = None) -> dict[str, dict[str, float]]:
    """Per source, the threshold that maximises contact F1 on at most ``cfg.calibration_windows``
    evenly spaced windows of ``ds`` (training episodes: the held-out ones must not choose it) and
    that F1: ``{"threshold": {source: ...}, "f1": {source: ...}}``."""
    n = min(len(ds), model.cfg.calibration_windows)
    idx = np.unique(np.linspace(0, len(ds) - 1, n).round().astype(np.int64))
    probs = contact_probabilities(model, ds, batch_size, generator, idx)
    best = {src: best_f1_threshold(probs[src], probs["gt"], model.cfg.threshold) for src in SOURCES}
    return {"threshold": {s: b[0] for s, b in best.items()}, "f1": {s: b[1] for s, b in best.items()}}


def flow2tactile_dims(store_arrays: dict[str, Any]) -> dict[str, int]:
    """Network sizes from the loaded store arrays."""
    return {"n_keypoints": int(store_arrays["keypoints"].shape[1]),
            "n_points": int(store_arrays["point_cloud"].shape[1])}
