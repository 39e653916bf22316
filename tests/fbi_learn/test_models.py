import dataclasses

import pytest
import torch

from fbi_data.rotation import rodrigues
from fbi_learn.config import GenerativeConfig, make_config
from fbi_learn.generative import alphas_cumprod, ddim_timesteps, make_targets, sample
from fbi_learn.layers import knn
from fbi_learn.train import build_model, model_dims


def _model(tiny_batch, overrides, model="policy"):
    store, _, norm, _ = tiny_batch
    cfg = make_config(None, overrides, model=model)
    torch.manual_seed(0)
    return build_model(cfg, model_dims(cfg, store.arrays), norm), cfg


@pytest.mark.parametrize("tactile, fusion", [
    ("tactile", "transformer"), ("tactile", "mlp"), ("tactile", "add"), ("none", "none"),
    ("tactile_link", "transformer"), ("tactile_force", "transformer")])
def test_policy_variants_predict_action_sequences(tiny_batch, tiny_overrides, tactile, fusion):
    model, cfg = _model(tiny_batch, tiny_overrides + [f"policy.tactile={tactile}", f"policy.fusion={fusion}"])
    batch = tiny_batch[3]
    out = model.predict_action(batch, torch.Generator().manual_seed(0))
    assert out["action_pred"].shape == (6, 16, 6) and out["action"].shape == (6, 8, 6)
    assert torch.isfinite(out["action_pred"]).all()
    nb = model.preprocess(batch)
    losses = model.compute_loss(nb, make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(1)))
    assert losses["loss"].ndim == 0 and torch.isfinite(losses["loss"])


@pytest.mark.parametrize("variant", [[], ["flow2tactile.tactile_loss=mse", "gen.objective=ddim"],
                                     ["flow2tactile.epe_weight=0", "flow2tactile.search_on_predicted=0"],
                                     ["flow2tactile.keypoint_motion=false"], ["flow2tactile.search_current_cloud=true"],
                                     ["flow2tactile.search_global=true"], ["flow2tactile.flow_keypoints=false"],
                                     ["flow2tactile.rigid_object_flow=false"],
                                     ["flow2tactile.rigid_object_flow=false", "flow2tactile.search_object_motion=false"],
                                     ["flow2tactile.search_object_motion=false"],
                                     ["flow2tactile.search_layers=0", "flow2tactile.input_hidden=8"],
                                     ["flow2tactile.input_norm=false", "flow2tactile.search_global=true"]])
def test_flow2tactile_shapes(tiny_batch, tiny_overrides, variant):
    model, cfg = _model(tiny_batch, tiny_overrides + variant, "flow2tactile")
    batch = tiny_batch[3]
    nb = model.preprocess(batch)
    flow = model.predict_flow(nb, torch.Generator().manual_seed(0))
    assert flow.shape == (6, 96, 3)
    for source in ("flow", "gt_flow", "pc"):
        p = model.predict_tactile(batch, torch.Generator().manual_seed(0), source=source)
        assert p.shape == (6, 24) and ((p >= 0) & (p <= 1)).all()
    nb = model.preprocess(tiny_batch[1].batch(torch.arange(16).numpy()))  # 16 // 8 = 2 self-consistency rows
    losses = model.compute_loss(nb, make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(1)))
    expected = {"loss", "loss_fm", "loss_cd", "loss_tactile", "loss_pc_tactile"}
    expected |= {"loss_sc"} if cfg.gen.objective == "shortcut" else set()
    assert expected | ({"loss_segment"} if cfg.flow2tactile.rigid_object_flow else set()) == set(losses)
    assert all(torch.isfinite(v) for v in losses.values())


def test_input_hidden_sets_the_per_point_networks_width_and_search_layers_the_keypoint_mixing(tiny_batch,
                                                                                               tiny_overrides):
    model, _ = _model(tiny_batch, tiny_overrides + ["flow2tactile.input_hidden=8", "flow2tactile.search_layers=0"],
                      "flow2tactile")
    for net in (model.flow.local, model.flow.point, model.flow.glob, model.flow.kin, model.segment.local):
        assert net[0].out_features == 8
    assert len(model.search.mix) == 0 and len(model.pc_search.mix) == 0
    wide, _ = _model(tiny_batch, tiny_overrides + ["flow2tactile.search_layers=2"], "flow2tactile")
    assert wide.flow.local[0].out_features == 64 and len(wide.search.mix) == 2
    # without the mixing layers, a keypoint's logit depends on its own neighbourhood only
    nb = model.preprocess(tiny_batch[3])
    flow = nb["flow"].clone().requires_grad_(True)
    logits = model.search_logits(nb, flow)
    near = knn(nb["keypoints"], nb["p_m"][:, 0] + model.normalizer.unnormalize("point_flow", flow.detach()),
               model.search.k)
    (grad,) = torch.autograd.grad(logits[0, 0], flow)
    touched = grad[0].abs().sum(-1).nonzero().flatten()
    assert set(touched.tolist()) <= set(near[0, 0].tolist())


def test_input_norm_off_takes_the_layernorms_out_of_the_per_point_networks_only(tiny_batch, tiny_overrides):
    def norms(net):
        return sum(isinstance(m, torch.nn.LayerNorm) for m in net)

    over = tiny_overrides + ["flow2tactile.search_global=true"]
    plain, _ = _model(tiny_batch, over, "flow2tactile")  # the default
    normed, _ = _model(tiny_batch, over + ["flow2tactile.input_norm=true"], "flow2tactile")
    inputs = ("flow.local", "flow.point", "flow.glob", "flow.kin", "segment.local", "search.token", "search.scene",
              "pc_search.token")
    for name in inputs:
        a, b = plain.get_submodule(name), normed.get_submodule(name)
        assert norms(a) == 0 and norms(b) == 2, name
        assert [m.weight.shape for m in a if isinstance(m, torch.nn.Linear)] == \
            [m.weight.shape for m in b if isinstance(m, torch.nn.Linear)]
    for name in ("flow.head", "segment.head", "search.place"):
        assert norms(plain.get_submodule(name)) == norms(normed.get_submodule(name)) > 0, name
    assert isinstance(plain.search.norm1, torch.nn.LayerNorm)


def test_flow_start_mean_is_the_sample_from_zero_noise_and_ignores_the_seed(tiny_batch, tiny_overrides):
    model, cfg = _model(tiny_batch, tiny_overrides, "flow2tactile")
    assert cfg.flow2tactile.flow_start == "mean"
    nb = model.preprocess(tiny_batch[3])
    a = model.predict_flow(nb, torch.Generator().manual_seed(0))
    b = model.predict_flow(nb, torch.Generator().manual_seed(1))
    zero = model.refine_flow(nb, sample(model, model.condition(nb), a.shape, model.gen, x0=torch.zeros(a.shape)))
    assert torch.equal(a, b) and torch.equal(a, zero)
    model.cfg = dataclasses.replace(model.cfg, flow_start="noise")
    c = model.predict_flow(nb, torch.Generator().manual_seed(0))
    d = model.predict_flow(nb, torch.Generator().manual_seed(1))
    noise = torch.randn(a.shape, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(c, d)
    assert torch.equal(c, model.refine_flow(nb, sample(model, model.condition(nb), a.shape, model.gen, x0=noise)))


@pytest.mark.parametrize("motion", [True, False])
def test_search_sees_the_keypoint_motion_only_when_enabled(tiny_batch, tiny_overrides, motion):
    # K(t-1) also places the object segmentation and the object-motion fit: off here
    model, _ = _model(tiny_batch, tiny_overrides + [f"flow2tactile.keypoint_motion={str(motion).lower()}",
                                                    "flow2tactile.rigid_object_flow=false",
                                                    "flow2tactile.search_object_motion=false"], "flow2tactile")
    batch = tiny_batch[3]
    moved = dict(batch, keypoints=batch["keypoints"].clone())
    moved["keypoints"][:, 0] -= 0.004  # same K(t), other K(t-1): only the keypoint motion differs
    for logits in (lambda nb: model.search_logits(nb, nb["flow"]), model.pc_logits):
        a, b = logits(model.preprocess(batch)), logits(model.preprocess(moved))
        assert torch.equal(a, b) != motion


def test_flow2tactile_tokens_get_the_flow_relative_to_the_keypoint_motion(tiny_batch, tiny_overrides):
    model, _ = _model(tiny_batch, tiny_overrides, "flow2tactile")
    nb = model.preprocess(tiny_batch[3])
    seen = {}
    model.search.token.register_forward_hook(lambda m, inp, out: seen.update(x=inp[0]))
    model.search_logits(nb, nb["flow"])
    # a point that moves exactly like its keypoint has zero relative motion
    flow_n = model.normalizer.normalize("point_flow", torch.zeros_like(nb["flow"]))
    nb["kp_motion"] = torch.zeros_like(nb["kp_motion"])
    model.search_logits(nb, flow_n)
    assert seen["x"].shape[-1] == 4 + (3 + 1) + 3 + 3  # offset, |offset|; flow, object probability; motions
    assert torch.allclose(seen["x"][..., -3:], torch.zeros(()), atol=1e-6)


@pytest.mark.parametrize("on", [True, False])
def test_flow_model_sees_the_keypoint_motion_only_with_flow_keypoints(tiny_batch, tiny_overrides, on):
    model, _ = _model(tiny_batch, tiny_overrides + [f"flow2tactile.flow_keypoints={str(on).lower()}"], "flow2tactile")
    batch = tiny_batch[3]
    moved = dict(batch, keypoints=batch["keypoints"].clone())
    moved["keypoints"][:, 1] += 0.004  # same clouds, the hand moved on by 4 mm
    a, b = (model.predict_flow(model.preprocess(x)) for x in (batch, moved))
    assert torch.equal(a, b) != on


def test_flow_prior_of_a_point_on_a_keypoint_is_that_keypoints_motion(tiny_batch, tiny_overrides):
    model, _ = _model(tiny_batch, tiny_overrides, "flow2tactile")
    nb = model.preprocess(tiny_batch[3])
    kp = nb["kp_m"]
    p_m = nb["p_m"].clone()
    p_m[:, 0, :5] = kp[:, 0, :5]  # five points of P(t-1) sit exactly on keypoints 0..4
    per_point, _ = model.flow.condition(p_m, *model._scales(p_m.device), kp,
                                        lambda f: model.normalizer.normalize("point_flow", f))
    expected = model.normalizer.normalize("point_flow", kp[:, 1, :5] - kp[:, 0, :5]).clamp(-4, 4)
    # inverse-distance weights (softened at 1 mm) put almost all weight on the coincident keypoint
    assert torch.allclose(per_point[:, :5, -3:], expected, atol=0.05)
    far = per_point[:, 5:, -3:]
    assert not torch.allclose(far, expected[:, :1].expand_as(far), atol=0.05)


def test_object_motion_fit_recovers_an_affine_flow_at_the_keypoints():
    from fbi_learn.config import Flow2TactileConfig
    from fbi_learn.flow2tactile import ObjectMotion

    torch.manual_seed(0)
    om = ObjectMotion(Flow2TactileConfig(rigid_object_flow=False))
    p0 = torch.rand(2, 300, 3) * 0.1  # m
    kp0 = torch.rand(2, 20, 3) * 0.1
    a = torch.tensor([[0.0, -0.3, 0.0], [0.3, 0.0, 0.0], [0.0, 0.0, 0.0]])  # a small rotation about z, per m
    b = torch.tensor([0.002, -0.001, 0.003])

    def field(x):  # the flow every point of the body follows (m)
        return x @ a.T + b

    # keypoints moving with the body: no relative motion, whatever weights the score gives
    scale = torch.full((3,), 100.0)  # flow units per m
    feats = om(p0, field(p0), kp0, field(kp0), scale)
    assert feats.shape == (2, 20, 4)
    assert torch.allclose(feats, torch.zeros(()), atol=0.02)
    # keypoints at rest: the fit gives the body's motion at each of them
    still = om(p0, field(p0), kp0, torch.zeros_like(kp0), scale)
    assert torch.allclose(still[..., :3], field(kp0) * 100.0, atol=0.02)


def test_rigid_object_flow_moves_the_object_points_as_one_body_and_keeps_the_others(tiny_batch, tiny_overrides):
    model, _ = _model(tiny_batch, tiny_overrides + ["flow2tactile.rigid_object_flow=true"], "flow2tactile")
    nb = model.preprocess(tiny_batch[3])
    obj = nb["is_object"]  # (B, 2, N) from point_segment
    nb["object_logits"] = 30.0 * (2 * obj - 1)  # a perfect segmentation
    flow_n = torch.randn(nb["flow"].shape) * 0.3
    refined = model.refine_flow(nb, flow_n)
    p0 = nb["p_m"][:, 0]
    moved = p0 + model.normalizer.unnormalize("point_flow", refined)
    for bi in range(p0.shape[0]):
        o = obj[bi, 0] > 0.5
        assert o.sum() > 10
        # rigid: the object's points keep their distances to each other (to float precision)
        exact = "donot_use_mm_for_euclid_dist"
        assert torch.allclose(torch.cdist(moved[bi, o], moved[bi, o], compute_mode=exact),
                              torch.cdist(p0[bi, o], p0[bi, o], compute_mode=exact), atol=1e-6)
        assert torch.allclose(refined[bi, ~o], flow_n[bi, ~o], atol=1e-5)
    nb_plain = model.preprocess(tiny_batch[3])
    model.segment = None  # without the segmentation the flow passes through
    assert torch.equal(model.refine_flow(nb_plain, flow_n), flow_n)


def test_rigid_object_motion_is_the_object_weighted_rigid_fit_at_the_keypoints():
    from fbi_learn.config import Flow2TactileConfig
    from fbi_learn.flow2tactile import ObjectMotion

    torch.manual_seed(0)
    om = ObjectMotion(Flow2TactileConfig(rigid_object_flow=True))
    assert om.score is None  # the weights are the segmentation's
    rot, t = rodrigues(torch.tensor([0.0, 0.0, 0.1])), torch.tensor([0.003, 0.0, -0.002])
    p0, kp0 = torch.rand(1, 300, 3) * 0.1, torch.rand(1, 20, 3) * 0.1
    flow = p0 @ rot.T + t - p0
    flow[:, 200:] = 0.0  # the hand's points, at rest, weighted out
    w = torch.cat([torch.ones(1, 200), torch.zeros(1, 100)], 1)
    scale = torch.full((3,), 100.0)
    feats = om(p0, flow, kp0, torch.zeros_like(kp0), scale, w)
    assert torch.allclose(feats[..., :3], ((kp0 @ rot.T + t - kp0) * 100.0).clamp(-4, 4), atol=1e-3)
    with pytest.raises(ValueError, match="object probabilities"):
        om(p0, flow, kp0, torch.zeros_like(kp0), scale)


def test_object_motion_reaches_the_search_only_when_enabled(tiny_batch, tiny_overrides):
    for on in (True, False):
        model, _ = _model(tiny_batch, tiny_overrides + [f"flow2tactile.search_object_motion={str(on).lower()}"],
                          "flow2tactile")
        nb = model.preprocess(tiny_batch[3])
        # change the flow only of points that stay out of every keypoint's neighbours: only a fit
        # over the whole cloud sees it
        moved = nb["p_m"][:, 0] + model.normalizer.unnormalize("point_flow", nb["flow"])
        rank = torch.cdist(nb["keypoints"], moved).argsort(-1)  # (B, K, N)
        gathered = torch.zeros(moved.shape[:2], dtype=torch.bool)
        for bi in range(moved.shape[0]):
            gathered[bi, rank[bi, :, :2 * model.cfg.search_knn].flatten()] = True
        far = nb["flow"].clone()
        assert (~gathered).any()
        far[~gathered] += 1e-3
        a, b = model.search_logits(nb, nb["flow"]), model.search_logits(nb, far)
        assert torch.equal(a, b) != on, on


@pytest.mark.parametrize("current", [True, False])
def test_search_sees_the_raw_current_cloud_only_when_enabled(tiny_batch, tiny_overrides, current):
    model, _ = _model(tiny_batch, tiny_overrides + [f"flow2tactile.search_current_cloud={str(current).lower()}"],
                      "flow2tactile")
    batch = tiny_batch[3]
    shifted = dict(batch, point_cloud=batch["point_cloud"].clone())
    shifted["point_cloud"][:, 1] += 0.003  # P(t) only: same P(t-1) and flow
    a, b = (model.search_logits(nb, nb["flow"]) for nb in map(model.preprocess, (batch, shifted)))
    assert torch.equal(a, b) != current


@pytest.mark.parametrize("glob", [True, False])
def test_search_sees_points_beyond_its_neighbours_only_with_the_global_feature(tiny_batch, tiny_overrides, glob):
    model, _ = _model(tiny_batch, tiny_overrides + [f"flow2tactile.search_global={str(glob).lower()}"], "flow2tactile")
    batch = tiny_batch[3]
    extra = batch["point_cloud"][:, :, :1] + 10.0  # one more point in both frames, 10 m away: nobody's neighbour
    far = dict(batch, point_cloud=torch.cat([batch["point_cloud"], extra], 2))
    a, b = model.pc_logits(model.preprocess(batch)), model.pc_logits(model.preprocess(far))
    assert torch.equal(a, b) != glob


def test_shortcut_targets_mix_self_consistency_and_flow_matching(tiny_batch, tiny_overrides):
    model, cfg = _model(tiny_batch, tiny_overrides)
    nb = model.preprocess(tiny_batch[1].batch(torch.arange(32).numpy()))
    tg = make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(0))
    assert tg.n_bootstrap == 32 // 8
    fm, sc = slice(tg.n_bootstrap, None), slice(0, tg.n_bootstrap)
    assert torch.all(tg.d[fm] == 1 / 128)
    torch.testing.assert_close(tg.v_target[fm], tg.x1[fm] - (1 - 1e-5) * tg.x0[fm])
    log2 = -torch.log2(tg.d[sc])
    assert torch.all(log2 == log2.round()) and log2.min() >= 0 and log2.max() <= 6  # d in {1 .. 1/64}
    assert torch.all(tg.t[sc] + tg.d[sc] <= 1.0)  # two half steps stay inside [0, 1]
    # x_t lies on the straight path between noise and data
    tb = tg.t.view(-1, 1, 1)
    torch.testing.assert_close(tg.x_t, (1 - (1 - 1e-5) * tb) * tg.x0 + tb * tg.x1)
    # pure: the same generator seed gives the same targets
    again = make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(0))
    assert torch.equal(again.v_target, tg.v_target) and torch.equal(again.t, tg.t)


def test_ddim_targets_and_schedule(tiny_batch, tiny_overrides):
    model, cfg = _model(tiny_batch, tiny_overrides + ["gen.objective=ddim"])
    nb = model.preprocess(tiny_batch[3])
    tg = make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(0))
    assert tg.n_bootstrap == 0 and torch.equal(tg.v_target, tg.x0) and torch.all(tg.d == 0)
    ab = alphas_cumprod(100)
    assert ab.shape == (100,) and torch.all(ab[1:] < ab[:-1]) and ab[0] > 0.99 and ab[-1] < 1e-3
    assert ddim_timesteps(cfg.gen) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    model, cfg = _model(tiny_batch, tiny_overrides + ["gen.objective=ddim", "gen.ddim_prediction=sample"])
    tg = make_targets(model, model.preprocess(tiny_batch[3]), cfg.gen, torch.Generator().manual_seed(0))
    assert torch.equal(tg.v_target, tg.x1)  # DP3's release: the clean action is the target


@pytest.mark.parametrize("model_name", ["policy", "flow2tactile"])
def test_regression_targets_are_the_clean_sample_from_zero_input(tiny_batch, tiny_overrides, model_name):
    model, cfg = _model(tiny_batch, tiny_overrides + ["gen.objective=regression"], model_name)
    nb = model.preprocess(tiny_batch[3])
    tg = make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(0))
    assert tg.n_bootstrap == 0 and torch.equal(tg.v_target, tg.x1) and not tg.x_t.any()
    assert torch.all(tg.t == 0) and torch.all(tg.d == 1)
    loss = model.compute_loss(nb, tg)["loss"]
    assert torch.isfinite(loss) and loss > 0


def test_regression_sampling_is_the_network_output_without_noise():
    """The regression head is called once on x = 0, t = 0, d = 1 and its output is the sample, whatever
    the generator: a deterministic policy."""
    x1 = torch.randn(3, 4, 2)
    m = _Counting(x1)
    cfg = GenerativeConfig(objective="regression")
    a = sample(m, None, x1.shape, cfg, torch.Generator().manual_seed(0))
    b = sample(m, None, x1.shape, cfg, torch.Generator().manual_seed(1))
    assert m.calls == 2
    torch.testing.assert_close(a, x1)
    assert torch.equal(a, b)


def test_a_regression_policy_fits_its_batch(tiny_batch, tiny_overrides):
    """A few Adam steps on one batch bring the regression head's sampled actions nearer the batch's own."""
    model, cfg = _model(tiny_batch, tiny_overrides + ["gen.objective=regression"])
    batch = tiny_batch[3]
    before = model.validate(batch, torch.Generator().manual_seed(0))["action_mse"]
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    nb = model.preprocess(batch)
    for _ in range(60):
        loss = model.compute_loss(nb, make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(0)))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert model.validate(batch, torch.Generator().manual_seed(0))["action_mse"] < 0.5 * before


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_ddim_sampling_with_an_exact_network_returns_the_clean_sample(prediction):
    """A network that knows the clean sample x1* (in [-1, 1]) predicts it, or the noise that goes with it,
    exactly: DDIM must then land on x1* whatever it predicts."""
    x1 = torch.rand(3, 4, 2) * 2 - 1
    cfg = GenerativeConfig(objective="ddim", ddim_prediction=prediction)
    ab = alphas_cumprod(cfg.ddim_train_steps)

    class Exact(torch.nn.Module):
        def velocity(self, x, t, d, cond):
            a = ab[(t * cfg.ddim_train_steps).round().long()].view(-1, 1, 1)
            return x1 if prediction == "sample" else (x - a.sqrt() * x1) / (1 - a).sqrt()

    out = sample(Exact(), None, x1.shape, cfg, torch.Generator().manual_seed(0))
    torch.testing.assert_close(out, x1, atol=1e-4, rtol=0)


class _Counting(torch.nn.Module):
    """A velocity field v = x1* - x0 known in closed form, counting its calls."""

    def __init__(self, x1):
        super().__init__()
        self.x1, self.calls = x1, 0

    def velocity(self, x, t, d, cond):
        self.calls += 1
        return (self.x1 - x) / (1 - t).clamp_min(1e-6).view(-1, 1, 1)


def test_one_step_sampling_follows_a_straight_flow_exactly():
    x1 = torch.randn(3, 4, 2)
    m = _Counting(x1)
    out = sample(m, None, x1.shape, GenerativeConfig(), torch.Generator().manual_seed(0))
    assert m.calls == 1
    torch.testing.assert_close(out, x1)
    m.calls = 0
    sample(m, None, x1.shape, GenerativeConfig(objective="ddim"), torch.Generator().manual_seed(0))
    assert m.calls == 10


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def test_one_step_sampling_is_deterministic_for_a_seed(tiny_batch, tiny_overrides, device):
    model, _ = _model(tiny_batch, tiny_overrides)
    model.to(device)

    def gen(seed):
        return torch.Generator(device=device).manual_seed(seed)

    a = model.predict_action(tiny_batch[3], gen(5))["action_pred"]
    b = model.predict_action(tiny_batch[3], gen(5))["action_pred"]
    c = model.predict_action(tiny_batch[3], gen(6))["action_pred"]
    assert a.device.type == device and torch.equal(a, b) and not torch.equal(a, c)


def test_horizon_must_fit_the_unet(tiny_batch, tiny_overrides):
    with pytest.raises(ValueError, match="data.horizon"):
        _model(tiny_batch, tiny_overrides + ["policy.unet_dims=[16,32,64]", "data.horizon=10",
                                                 "data.n_action_steps=4"])


def _replayed_flow2tactile(replayed_store, overrides):
    """A Flow2Tactile model and a dataset of every window of the store made by the real pipeline."""
    import numpy as np

    from fbi_learn.dataset import WindowDataset, fit_normalizer, open_store, required_keys

    cfg = make_config(None, overrides, model="flow2tactile")
    store = open_store(replayed_store, required_keys("flow2tactile", object_segment=True))
    ds = WindowDataset(store, np.arange(store.n_episodes), cfg.data.horizon)
    torch.manual_seed(0)
    return build_model(cfg, model_dims(cfg, store.arrays), fit_normalizer(ds)), cfg, ds


def _loss_and_grads(model, cfg, nb):
    model.zero_grad(set_to_none=True)
    losses = model.compute_loss(nb, make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(3)))
    losses["loss"].backward()
    return {k: float(v.detach()) for k, v in losses.items()}, [p.grad.clone() for p in model.parameters() if p.grad is not None]


@pytest.mark.parametrize("current", [False, True])
def test_cached_neighbours_are_the_direct_search_and_train_the_same(replayed_store, tiny_overrides, current):
    import numpy as np

    from fbi_learn.flow2tactile import NEIGHBOUR_KEYS, cache_neighbours
    from fbi_learn.layers import knn

    model, cfg, ds = _replayed_flow2tactile(
        replayed_store, tiny_overrides + [f"flow2tactile.search_current_cloud={str(current).lower()}"])
    idx = np.linspace(0, len(ds) - 1, 16).astype(np.int64)  # 16 windows: 2 self-consistency rows, 8 searched on GT flow
    direct = ds.batch(idx)
    cache_neighbours(model, ds)
    filled, served = ds.batch(idx), ds.batch(idx[::-1].copy())  # the first fills the cache, the second reads it
    assert set(NEIGHBOUR_KEYS) <= set(filled) and not set(NEIGHBOUR_KEYS) & set(direct)
    for key in NEIGHBOUR_KEYS:
        assert torch.equal(served[key], filled[key].flip(0))
    nb_direct, nb_cached = model.preprocess(direct), model.preprocess(filled)
    p0, p1 = nb_direct["p_m"][:, 0], nb_direct["p_m"][:, 1]
    kp0, kp1 = nb_direct["kp_m"][:, 0], nb_direct["kp_m"][:, 1]
    f2t = cfg.flow2tactile
    gt_moved = p0 + model.normalizer.unnormalize("point_flow", nb_direct["flow"])
    assert torch.equal(nb_cached["nn_flow"], knn(p0, p1, f2t.flow_knn))
    assert torch.equal(nb_cached["nn_keypoints"], torch.stack([knn(p0, kp0, 4), knn(p1, kp1, 4)], 1))
    assert torch.equal(nb_cached["nn_pc"], knn(kp1, nb_direct["p_m"].flatten(1, 2), f2t.search_knn))
    search_cloud = torch.cat([gt_moved, p1], 1) if current else gt_moved  # the raw P(t) after the flowed P(t-1)
    assert torch.equal(nb_cached["nn_search_gt"], knn(kp1, search_cloud, f2t.search_knn))
    assert int(nb_cached["nn_search_gt"].max()) >= (p0.shape[1] if current else 0)
    loss_d, grads_d = _loss_and_grads(model, cfg, nb_direct)
    loss_c, grads_c = _loss_and_grads(model, cfg, nb_cached)
    assert loss_c == pytest.approx(loss_d, rel=1e-5, abs=1e-7)
    assert len(grads_c) == len(grads_d) and all(torch.allclose(a, b, rtol=1e-4, atol=1e-7) for a, b in zip(grads_c, grads_d))


def test_a_training_step_with_the_cpu_fast_paths_is_the_direct_computation(replayed_store, tiny_overrides, monkeypatch):
    """Loss and gradients of a Flow2Tactile step (k-d tree searches, narrow-input Linear backward, pooling
    before the ReLU, per-row columns of a Linear applied once) against the same step written directly."""
    import numpy as np
    from torch.nn import functional as F

    import fbi_learn.flow2tactile as f2t_module
    from fbi_learn.layers import Linear

    model, cfg, ds = _replayed_flow2tactile(replayed_store, tiny_overrides)
    nb = model.preprocess(ds.batch(np.linspace(0, len(ds) - 1, 16).astype(np.int64)))
    fast_loss, fast_grads = _loss_and_grads(model, cfg, dict(nb))

    def dense_knn(query, points, k):  # the whole float64 distance matrix, no expansion rounding
        d = (query.detach().double()[:, :, None] - points.detach().double()[:, None]).norm(dim=-1)
        return d.argsort(dim=-1, stable=True)[..., :min(k, points.shape[1])]

    monkeypatch.setattr(f2t_module, "knn", dense_knn)
    monkeypatch.setattr(f2t_module, "max_pool", lambda net, x, dim: net(x).amax(dim))
    monkeypatch.setattr(f2t_module, "broadcast_linear", lambda layer, x, g: layer(
        torch.cat([x, g[:, None].expand(-1, x.shape[1], -1)], -1)))
    monkeypatch.setattr(Linear, "forward", lambda self, x: F.linear(x, self.weight, self.bias))
    ref_loss, ref_grads = _loss_and_grads(model, cfg, dict(nb))
    assert fast_loss == pytest.approx(ref_loss, rel=1e-5, abs=1e-7)
    assert len(fast_grads) == len(ref_grads) > 100
    # float rounding only: each path alone is exact or within 1e-5 (tests/fbi_learn/test_layers.py); through the
    # segmentation's probabilities and the LayerNorms it reaches small, cancelling sums such as the queries' gradient
    flat_fast, flat_ref = torch.cat([g.flatten() for g in fast_grads]), torch.cat([g.flatten() for g in ref_grads])
    assert float((flat_fast - flat_ref).norm() / flat_ref.norm()) < 1e-5
    assert all(float((a - b).norm()) <= 1e-3 * float(b.norm()) + 1e-9 for a, b in zip(fast_grads, ref_grads))


@pytest.mark.parametrize("stride", [1, 3])
def test_strided_keypoint_mixing_is_the_transformer_layer_with_the_other_keys_masked(tiny_overrides, stride):
    from fbi_learn.flow2tactile import TactileSearch

    cfg = make_config(None, tiny_overrides + [f"flow2tactile.search_mix_stride={stride}", "flow2tactile.search_heads=2"],
                      model="flow2tactile").flow2tactile
    torch.manual_seed(0)
    search = TactileSearch(10, 3, cfg, point_motion=True)
    layer = search.mix[0]
    h = torch.randn(2, 10, cfg.search_dim)
    masked = torch.ones(10, 10, dtype=torch.bool)
    masked[:, ::stride] = False  # True: not attended
    ref = layer(h, src_mask=masked)
    got = search.mix_strided(layer, h)
    assert got.shape == h.shape and torch.allclose(got, ref, atol=1e-5)
    if stride > 1:  # a key it skips does not reach any keypoint; a key it keeps does
        nudged = h.clone()
        nudged[:, 1] += torch.randn(cfg.search_dim)  # not a constant shift, which the layer's LayerNorm removes
        assert torch.allclose(search.mix_strided(layer, nudged)[:, 0], got[:, 0], atol=1e-6)
        nudged[:, 3] += torch.randn(cfg.search_dim)
        assert not torch.allclose(search.mix_strided(layer, nudged)[:, 0], got[:, 0], atol=1e-4)


def test_chamfer_through_its_argmin_pairs_is_the_dense_minimum_in_value_and_gradient(replayed_store):
    import numpy as np

    from fbi_learn.dataset import open_store
    from fbi_learn.flow2tactile import chamfer

    a = open_store(replayed_store, ("point_cloud", "point_flow")).arrays
    t = np.array([3, 10, 40, 70])
    current = torch.from_numpy(a["point_cloud"][t + 1])  # P(t): (4, 96, 3) m
    torch.manual_seed(0)
    moved = torch.from_numpy(a["point_cloud"][t] + a["point_flow"][t]) + 0.002 * torch.randn(4, 96, 3)
    ref_moved = moved.double().requires_grad_(True)
    d = torch.cdist(current.double(), ref_moved).pow(2)  # the dense formula, in float64
    ref = d.amin(2).mean(1) + d.amin(1).mean(1)
    ref.sum().backward()
    assert torch.allclose(chamfer(current, moved).double(), ref, rtol=1e-5)  # float32, as trained
    # in float64 the nearest pairs are unambiguous: the gradient through them is the dense minimum's
    moved64 = moved.double().requires_grad_(True)
    got = chamfer(current.double(), moved64)
    got.sum().backward()
    assert torch.allclose(got, ref, rtol=1e-12)
    assert torch.allclose(moved64.grad, ref_moved.grad, rtol=1e-9, atol=1e-15) and ref_moved.grad.abs().max() > 0


@pytest.mark.parametrize("heads", [1, 4])
def test_single_query_attention_is_the_modules_multihead_attention_in_value_and_gradient(tiny_batch, tiny_overrides,
                                                                                          heads):
    model, _ = _model(tiny_batch, tiny_overrides + ["flow2tactile.search_dim=32", f"flow2tactile.search_heads={heads}"],
                      "flow2tactile")
    mha = model.search.cross
    with torch.no_grad():  # biases away from zero, so that moving them onto the queries is tested
        mha.in_proj_bias.normal_()
    q, tok, grad = torch.randn(3, 7, 32), torch.randn(3, 7, 5, 32), torch.randn(3, 7, 32)

    def run(fn):
        mha.zero_grad()
        qi, ti = q.clone().requires_grad_(True), tok.clone().requires_grad_(True)
        out = fn(qi, ti)
        out.backward(grad)
        return [out, qi.grad, ti.grad] + [p.grad.clone() for p in mha.parameters()]

    ref = run(lambda qi, ti: mha(qi.reshape(21, 1, 32), ti.reshape(21, 5, 32), ti.reshape(21, 5, 32),
                                 need_weights=False)[0].view(3, 7, 32))
    got = run(model.search.attend)
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(got, ref))
    assert ref[1].abs().max() > 1e-3 and ref[2].abs().max() > 1e-3  # the gradients compared are not zero


@pytest.mark.parametrize("model_name", ["policy", "flow2tactile"])
def test_self_consistency_targets_condition_only_their_rows_and_equal_the_full_batch_ones(tiny_batch, tiny_overrides,
                                                                                          model_name):
    model, cfg = _model(tiny_batch, tiny_overrides, model_name)
    nb = model.preprocess(tiny_batch[1].batch(torch.arange(24).numpy()))  # 24 // 8 = 3 bootstrap rows
    with torch.no_grad():
        targets = make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(5))
        n = targets.n_bootstrap
        full = model.condition(nb)  # what the targets were built from before: the whole batch's condition, sliced
        cond = tuple(c[:n] for c in full) if isinstance(full, tuple) else full[:n]
        half, xs, ts = targets.d[:n] / 2, targets.x_t[:n], targets.t[:n]
        v1 = model.velocity(xs, ts, half, cond)
        v2 = model.velocity(xs + half.view(-1, *[1] * (xs.dim() - 1)) * v1, ts + half, half, cond)
    clip = cfg.gen.target_clip
    assert n == 3 and torch.allclose(targets.v_target[:n], ((v1 + v2) / 2).clamp(-clip, clip), atol=1e-5)
