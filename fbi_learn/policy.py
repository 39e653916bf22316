"""The visuotactile shortcut policy (paper §III-A/B): encoders, fusion, conditional U-Net."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .config import GenerativeConfig, PolicyConfig
from .encoders import PointEncoder, StateEncoder, TactileEncoder
from .fusion import make_fusion
from .generative import Targets, sample
from .layers import mlp
from .normalize import MinMaxNormalizer
from .object_goal import N_FEATURES, object_to_goal, true_object_to_goal
from .unet import ConditionalUnet1D


class VisuotactilePolicy(nn.Module):
    """Predicts the action sequence A(t) (H, A) from s, P at t-1 and t, R(t) and the goal cloud.

    dims: ``state_dim`` J, ``action_dim`` A, ``tactile_dim`` (K, L or 0), ``horizon`` H.
    Raw (unnormalised) batches go through :meth:`preprocess`; the normaliser is fitted
    on the training split and saved beside the weights.
    """

    #: the submodules ``train.compile`` compiles
    COMPILED_PARTS = ("state_enc", "point_enc", "tactile_enc", "fusion", "unet", "goal_enc")

    def __init__(self, cfg: PolicyConfig, gen: GenerativeConfig, dims: dict[str, int],
                 normalizer: MinMaxNormalizer):
        super().__init__()
        self.cfg, self.gen, self.dims, self.normalizer = cfg, gen, dict(dims), normalizer
        if dims["horizon"] % 2 ** (len(cfg.unet_dims) - 1):
            raise ValueError("config field 'data.horizon' must be divisible by 2 ** (len(policy.unet_dims) - 1)")
        self.state_enc = StateEncoder(dims["state_dim"], cfg.state_hidden, cfg.state_out)
        self.point_enc = PointEncoder(cfg.point_hidden, cfg.visual_out, cfg.object_tag)
        self.goal_enc = mlp([N_FEATURES, cfg.state_hidden[0], cfg.state_out]) if cfg.object_goal else None
        self.tactile_enc = (TactileEncoder(dims["tactile_dim"], cfg.tactile_hidden, cfg.tactile_out)
                            if cfg.tactile != "none" else None)
        self.fusion = make_fusion(cfg.fusion, cfg.visual_out, cfg.tactile_out, cfg.fusion_tokens, cfg.fusion_heads)
        cond_dim = cfg.state_out * (1 + cfg.object_goal) + self.fusion.out_dim
        self.unet = ConditionalUnet1D(dims["action_dim"], cond_dim, cfg.unet_dims,
                                      cfg.kernel_size, cfg.n_groups, cfg.embed_dim)

    # --- data -------------------------------------------------------------------------
    def preprocess(self, batch: dict[str, torch.Tensor], device: torch.device | str | None = None,
                   tactile: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Normalise a raw window batch; ``tactile (B, K)`` overrides the dataset's R(t)
        (vision-only mode: the Flow2Tactile prediction)."""
        dev = device or next(self.parameters()).device
        n = self.normalizer
        nb = {
            "state": n.normalize("state", batch["state"].to(dev)),
            "point_cloud": n.normalize("point_cloud", batch["point_cloud"].to(dev)),
            "goal": n.normalize("point_cloud", batch["goal"].to(dev)),
        }
        if self.cfg.goal_frame:  # the normaliser is affine per axis: a shift after it is a shift before it
            centre = nb["goal"].mean(1)
            nb["point_cloud"] = nb["point_cloud"] - centre[:, None, None]
            nb["goal"] = nb["goal"] - centre[:, None]
        if self.cfg.object_tag:
            nb["is_object"] = (batch["segment"].to(dev) == 0).to(nb["point_cloud"].dtype)
        if self.cfg.object_goal_truth and self.training:  # the config asks object_goal with it
            nb["object_goal"] = true_object_to_goal(batch["point_cloud"][:, 1].to(dev), batch["segment"][:, 1].to(dev),
                                                    batch["object_pose"].to(dev), batch["goal_pose"].to(dev))
        elif self.cfg.object_goal and "object_goal" in batch:  # the window's fit, kept by the dataset
            nb["object_goal"] = batch["object_goal"].to(dev)
        elif self.cfg.object_goal:
            nb["object_goal"] = object_to_goal(batch["point_cloud"][:, 1].to(dev), batch["segment"][:, 1].to(dev),
                                               batch["goal"].to(dev))
        if "action" in batch:
            nb["action"] = n.normalize("action", batch["action"].to(dev))
        if self.cfg.tactile != "none":
            if tactile is not None:
                r = tactile.to(dev)
            else:
                r = batch[self.cfg.tactile][:, 1].to(dev)
                if self.cfg.tactile == "tactile_force":
                    r = n.normalize("tactile_force", r[..., None])[..., 0]
            nb["tactile"] = r
        return nb

    # --- generative interface ---------------------------------------------------------
    def target(self, nb: dict[str, torch.Tensor]) -> torch.Tensor:
        return nb["action"]

    def features(self, nb: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """(F_s, F_fuse[, F_goal]): the state feature, the fused visuotactile feature and, with
        ``object_goal``, the feature of the object's motion to the goal."""
        f_s = self.state_enc(nb["state"])
        f_v = self.point_enc(nb["point_cloud"], nb["goal"], nb.get("is_object"))
        f_tac = self.tactile_enc(nb["tactile"]) if self.tactile_enc is not None else None
        f_goal = (self.goal_enc(nb["object_goal"]),) if self.goal_enc is not None else ()
        return (f_s, self.fusion(f_v, f_tac), *f_goal)

    def condition(self, nb: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.cat(self.features(nb), dim=-1)

    def velocity(self, x: torch.Tensor, t: torch.Tensor, d: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.unet(x, t, d, cond)

    # --- training / inference ---------------------------------------------------------
    def compute_loss(self, nb: dict[str, torch.Tensor], targets: Targets) -> dict[str, torch.Tensor]:
        """MSE of the network output against the targets (flow matching + self-consistency)."""
        v = self.velocity(targets.x_t, targets.t, targets.d, self.condition(nb))
        err = (v - targets.v_target).pow(2).flatten(1).mean(1)
        k = targets.n_bootstrap
        out = {"loss": err.mean(), "loss_fm": err[k:].mean()}
        if k:
            out["loss_sc"] = err[:k].mean()
        return out

    @torch.no_grad()
    def predict_action(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                       tactile: torch.Tensor | None = None, steps: int | None = None) -> dict[str, torch.Tensor]:
        """``{"action_pred": (B, H, A), "action": executed (B, n_action_steps, A)}`` in raw units."""
        nb = self.preprocess(batch, tactile=tactile)
        cond = self.condition(nb)
        b = cond.shape[0]
        x = sample(self, cond, (b, self.dims["horizon"], self.dims["action_dim"]), self.gen, generator,
                   cond.device, steps)
        a = self.normalizer.unnormalize("action", x)
        return {"action_pred": a, "action": a[:, 1:1 + self.dims["n_action_steps"]]}

    @torch.no_grad()
    def validate(self, batch: dict[str, torch.Tensor], generator: torch.Generator) -> dict[str, float]:
        """Action MSE (normalised units) of sampled sequences on a raw batch."""
        pred = self.predict_action(batch, generator)["action_pred"]
        n = self.normalizer
        err = F.mse_loss(n.normalize("action", pred), n.normalize("action", batch["action"].to(pred.device)))
        return {"action_mse": float(err)}


def cache_object_goal(ds: Any, device: torch.device | str = "cpu") -> None:
    """Let ``ds`` (a WindowDataset) keep each window's :func:`object_to_goal` features (``policy.object_goal``)
    from the first batch that holds it: the five-start ICP depends on the window's P(t) and goal cloud alone, and
    fitting it anew for every batch made it most of a CPU training step. On a CUDA ``device`` the ICP runs there,
    for every window at once before training: a CPU fits 20 to 27 ms a window at any batch size
    (docs/benchmarks.md), so there it stays lazy."""
    device = torch.device(device)

    def object_goal(batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        feats = object_to_goal(batch["point_cloud"][:, 1].to(device), batch["segment"][:, 1].to(device),
                               batch["goal"].to(device))
        return {"object_goal": feats.cpu().numpy().astype(np.float32)}

    ds.cache_with(object_goal)
    if device.type == "cuda":
        ds.fill_cache()


def policy_dims(store_arrays: dict[str, Any], cfg: PolicyConfig, horizon: int, n_action_steps: int) -> dict[str, int]:
    """Network sizes from the loaded store arrays."""
    tac = 0 if cfg.tactile == "none" else int(store_arrays[cfg.tactile].shape[1])
    return {"state_dim": int(store_arrays["state"].shape[1]), "action_dim": int(store_arrays["action"].shape[1]),
            "tactile_dim": tac, "horizon": horizon, "n_action_steps": n_action_steps}
