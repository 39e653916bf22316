"""Typed run configuration for ``fbi-learn``: every default lives here.

A run is described by one :class:`RunConfig` (nested dataclasses). It is built from
defaults, then a JSON file (``--config``), then ``--set section.key=value`` overrides,
validated in ``__post_init__`` with errors that name the field, and saved as
``config.json`` beside the checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fbi_data.config import apply_overrides, load_config

MODELS = ("policy", "flow2tactile")
OBJECTIVES = ("shortcut", "ddim", "regression")
DDIM_PREDICTIONS = ("epsilon", "sample")
FUSIONS = ("transformer", "mlp", "add", "none")
TACTILE_INPUTS = ("tactile", "tactile_force", "tactile_link", "none")
TACTILE_LOSSES = ("bce", "mse")
FLOW_STARTS = ("mean", "noise")
PRECISIONS = ("fp32", "tf32", "bf16")
LR_SCHEDULES = ("constant", "cosine")


def _positive(name: str, value: float) -> None:
    if not value > 0:
        raise ValueError(f"config field '{name}' must be > 0, got {value!r}")


def _choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"config field '{name}' must be one of {list(choices)}, got {value!r}")


@dataclass
class DataConfig:
    """Windows read from the store (see docs/dataset-format.md)."""

    horizon: int = 16
    """H: length of the predicted action sequence."""
    n_action_steps: int = 8
    """Actions executed per prediction (the slice [1, 1 + n_action_steps) of the horizon)."""
    val_fraction: float = 0.2
    """Share of episodes held out for validation / evaluation (at least one episode)."""
    episodes: int | None = None
    """Use only the first N training episodes (after the split): data-scale studies."""

    def __post_init__(self) -> None:
        _positive("data.horizon", self.horizon)
        _positive("data.n_action_steps", self.n_action_steps)
        if self.n_action_steps > self.horizon - 1:
            raise ValueError("config field 'data.n_action_steps' must be <= data.horizon - 1")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"config field 'data.val_fraction' must be in (0, 1), got {self.val_fraction}")
        if self.episodes is not None:
            _positive("data.episodes", self.episodes)


@dataclass
class GenerativeConfig:
    """How the velocity / noise network is trained and sampled (shared by both models)."""

    objective: str = "shortcut"
    """``shortcut`` (Frans et al. 2024), ``ddim`` (DP3-like diffusion baseline) or ``regression``: the same
    network fed x = 0, t = 0, d = 1 and trained to output the clean sample (MSE), a deterministic head that
    departs from the paper's generative policy (docs/results.md measures both)."""
    bootstrap_every: int = 8
    """1 / (fraction of each batch given self-consistency targets)."""
    log2_sections: int = 7
    """Step sizes d = 1, 1/2, ..., 1/2**log2_sections (1/128 by default); FM uses the smallest."""
    targets_from_ema: bool = True
    """Build self-consistency targets with the EMA weights (as the reference code does)."""
    target_clip: float = 4.0
    """Clip of the bootstrapped velocity targets (reference code)."""
    sample_steps: int = 1
    """Shortcut inference steps (1 = one-step sampling with d = 1); a power of two."""
    ddim_train_steps: int = 100
    """Diffusion steps of the DDIM baseline's training noise schedule."""
    ddim_inference_steps: int = 10
    """DDIM sampling steps at inference (the paper's DP3 baseline: 10)."""
    ddim_prediction: str = "epsilon"
    """What the DDIM network predicts: the noise ``epsilon`` or, as DP3's release (``prediction_type: sample``),
    the clean action ``sample``."""

    def __post_init__(self) -> None:
        _choice("gen.objective", self.objective, OBJECTIVES)
        _positive("gen.bootstrap_every", self.bootstrap_every)
        _positive("gen.log2_sections", self.log2_sections)
        _positive("gen.sample_steps", self.sample_steps)
        if self.sample_steps & (self.sample_steps - 1) or self.sample_steps > 2**self.log2_sections:
            raise ValueError("config field 'gen.sample_steps' must be a power of two <= 2**gen.log2_sections")
        _positive("gen.ddim_train_steps", self.ddim_train_steps)
        _positive("gen.ddim_inference_steps", self.ddim_inference_steps)
        _choice("gen.ddim_prediction", self.ddim_prediction, DDIM_PREDICTIONS)
        if self.ddim_inference_steps > self.ddim_train_steps:
            raise ValueError("config field 'gen.ddim_inference_steps' must be <= gen.ddim_train_steps")


@dataclass
class PolicyConfig:
    """Visuotactile shortcut policy (paper §III-A/B). Defaults are Simple-DP3 sized."""

    tactile: str = "tactile"
    """Tactile input: dense binary ``tactile``, dense ``tactile_force``, sparse ``tactile_link``, or ``none``."""
    fusion: str = "transformer"
    """``transformer`` (ours), ``mlp``, ``add`` or ``none`` (no tactile)."""
    state_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the robot-state MLP (2 widths: a 3-layer MLP)."""
    state_out: int = 64
    """Width of the state feature."""
    point_hidden: tuple[int, ...] = (64, 128, 256)
    """Hidden widths of the per-point MLP of the point-cloud encoder (3 widths), max-pooled."""
    visual_out: int = 128
    """Width of the point-cloud feature."""
    tactile_hidden: tuple[int, ...] = (256, 128, 128)
    """Hidden widths of the tactile MLP (3 widths: a 4-layer MLP)."""
    tactile_out: int = 128
    """Width of the tactile feature."""
    fusion_tokens: int = 4
    """Visual and tactile features are split into this many tokens for cross-attention."""
    fusion_heads: int = 4
    """Attention heads of the visuotactile cross-attention."""
    unet_dims: tuple[int, ...] = (128, 256, 384)
    """Channels per level of the 1D conditional U-Net over the action horizon."""
    kernel_size: int = 5
    """Temporal kernel of the U-Net's convolutions."""
    n_groups: int = 8
    """GroupNorm groups of the U-Net (divides every width of unet_dims)."""
    embed_dim: int = 128
    """Width of the sinusoidal embeddings of t and d."""
    flow2tactile_run: str | None = None
    """A trained flow2tactile run dir: enables vision-only eval / bench (tactile predicted)."""
    goal_frame: bool = False
    """Express P(t-1), P(t) and the goal cloud relative to the goal cloud's centroid (after normalisation), so
    that a point's feature says where it lies with respect to the goal. Off: the paper's world-frame clouds."""
    object_tag: bool = False
    """Tag each point of P(t-1), P(t) as object or not (``point_segment`` 0, the rendered segmentation, as
    Flow2Tactile's rigid object flow reads it), so that the encoder can pool the object apart from the hand.
    Off: the paper's xyz clouds."""
    object_goal: bool = False
    """Also condition on the rigid motion from the object's visible points to the goal cloud
    (:mod:`fbi_learn.object_goal`, ICP), through an MLP of its own. Off: the paper's inputs."""
    object_goal_truth: bool = False
    """With ``object_goal``: train that input on the true motion (the store's ``object_pose`` and
    ``goal_pose``), run it on the ICP fit (evaluation and closed loop). Off: ICP in training too."""

    @property
    def uses_segment(self) -> bool:
        """Whether the policy reads ``point_segment``."""
        return self.object_tag or self.object_goal

    def __post_init__(self) -> None:
        if self.object_goal_truth and not self.object_goal:
            raise ValueError("config field 'policy.object_goal_truth' needs 'policy.object_goal' true")
        _choice("policy.tactile", self.tactile, TACTILE_INPUTS)
        _choice("policy.fusion", self.fusion, FUSIONS)
        if (self.tactile == "none") != (self.fusion == "none"):
            raise ValueError("config fields 'policy.tactile' and 'policy.fusion' must both be 'none' or neither")
        for name in ("state_out", "visual_out", "tactile_out", "fusion_tokens", "fusion_heads",
                     "kernel_size", "n_groups", "embed_dim"):
            _positive(f"policy.{name}", getattr(self, name))
        if len(self.point_hidden) != 3:
            raise ValueError("config field 'policy.point_hidden' must list 3 widths (3-layer per-point MLP)")
        if len(self.state_hidden) != 2:
            raise ValueError("config field 'policy.state_hidden' must list 2 widths (3-layer MLP)")
        if len(self.tactile_hidden) != 3:
            raise ValueError("config field 'policy.tactile_hidden' must list 3 widths (4-layer MLP)")
        if self.visual_out % self.fusion_tokens or self.tactile_out % self.fusion_tokens:
            raise ValueError("config fields 'policy.visual_out' and 'policy.tactile_out' must be divisible by policy.fusion_tokens")
        if (self.visual_out // self.fusion_tokens) % self.fusion_heads:
            raise ValueError("config field 'policy.fusion_heads' must divide policy.visual_out / policy.fusion_tokens")
        if self.fusion == "add" and self.tactile_out != self.visual_out:
            raise ValueError("config field 'policy.tactile_out' must equal policy.visual_out for fusion 'add'")
        if not self.unet_dims or any(d % self.n_groups for d in self.unet_dims):
            raise ValueError("config field 'policy.unet_dims' must be non-empty and divisible by policy.n_groups")


@dataclass
class Flow2TactileConfig:
    """Flow2Tactile (paper §III-C): shortcut flow model + transformer search module."""

    flow_knn: int = 16
    """Neighbours in P(t) of each point of P(t-1) for the flow embedding."""
    flow_width: int = 128
    """Width of the flow model's per-point network."""
    input_hidden: int = 64
    """Hidden width of the per-point input networks: the flow model's neighbourhood, point, global and
    keypoint encoders (each 3 to 7 inputs -> ``input_hidden`` -> ``flow_width``) and the object
    segmentation's. They run over every point (and every point's neighbours): at ``tiny`` size they are
    most of a step's arithmetic."""
    input_norm: bool = False
    """LayerNorm between the layers of the per-point and per-neighbour networks: the flow model's four
    input networks, the segmentation's neighbourhood network and the search modules' token (and scene)
    networks. Off (every preset), they are Linear + ReLU, as PointNet's: without them every contact source
    learned better at ``tiny`` and ``cpu`` sizes (docs/learning.md), and at ``paper`` size on a GPU they were
    45 % of a step's kernel time (docs/benchmarks.md). The heads and the search's transformer keep theirs."""
    embed_dim: int = 64
    """Width of the sinusoidal embeddings of t and d in the flow model."""
    search_knn: int = 16
    """Points of the cloud gathered around each keypoint by the search module."""
    search_dim: int = 64
    """Width of the search module's tokens."""
    search_heads: int = 4
    """Attention heads of the search module."""
    search_layers: int = 1
    """Self-attention layers across keypoints after the local cross-attention (0: each keypoint's
    logit from its own neighbourhood and query alone)."""
    search_mix_stride: int = 1
    """Keys and values of the self-attention across keypoints: every ``search_mix_stride``-th keypoint's
    token (1: all of them, the transformer layer as written). Every keypoint still queries; at s > 1
    the attention costs about 1 / s (docs/benchmarks.md: at ``tiny`` size, a fifth of a CPU step at s = 1)."""
    search_radius: float = 0.02
    """Length scale (m) dividing keypoint-to-point offsets in the search module."""
    chamfer_weight: float = 1.0
    """Weight of the paper's Chamfer loss CD(P(t), P(t-1) + f) on the flow-matching part."""
    epe_weight: float = 1.0
    """Weight of the supervised flow-matching loss on the dataset's GT flow (0 = paper's unsupervised CD only)."""
    flow_start: str = "mean"
    """Where the one-step flow sample starts: ``mean`` (x0 = 0, the noise's mean: deterministic, and a
    point estimate nearer the true flow than a random draw) or ``noise`` (x0 ~ N(0, I), the paper's
    sampling). The search module trains on flows sampled the same way."""
    search_on_predicted: float = 0.5
    """Share of each batch whose search input is the model's own one-step flow (detached) instead of
    the GT flow, so the search learns on the flow it sees at inference."""
    tactile_loss: str = "bce"
    """``bce`` on logits (default) or the paper's ``mse`` on sigmoid outputs."""
    tactile_weight: float = 1.0
    """Weight of the tactile loss."""
    pos_weight: float = 1.0
    """BCE weight of in-contact keypoints: contact is rare in replayed data (2 to 5 % of keypoint
    frames), and an unweighted loss lets small models settle on all-zero."""
    keypoint_motion: bool = True
    """Give both search modules the keypoints' motion K(t) - K(t-1) (known from the joint states),
    and Flow2Tactile's tokens each gathered point's flow relative to it (False: paper's T_s(K(t), f))."""
    flow_keypoints: bool = True
    """Condition the flow model on the keypoints K(t-1), K(t) near each point (known from the joint
    states): the hand's points move with them, and the object's points in contact too (False: the
    paper's flow from the two clouds alone)."""
    search_global: bool = False
    """Add to each keypoint's query a max-pooled feature of the whole searched cloud and the keypoint's
    place (offset from the keypoints' centroid): most contacts are hidden from the camera, so the
    points nearest a keypoint in contact are rarely the object's; its pose must come from further away."""
    search_current_cloud: bool = False
    """Flow2Tactile's search also gathers from the raw P(t) (tagged, no flow), not only from
    P(t-1) + f: the exact current geometry that PC->Tactile sees, plus the flow."""
    search_object_motion: bool = True
    """Add to each keypoint's query the motion that a learnt-weighted affine fit of the flow gives
    at K(t-1), relative to the keypoint's own motion (``flow2tactile.ObjectMotion``): a keypoint in
    contact moves with the object, and the fit reaches contacts the camera cannot see."""
    rigid_object_flow: bool = True
    """Segment the manipulated object's points in both clouds (a per-point network supervised by the
    store's ``point_segment``) and replace their predicted flow by one rigid motion, refined by ICP
    from P(t-1) to P(t): the object is rigid, and a per-point flow of it is far noisier than the
    motion its hundreds of points agree on. The search sees each point's object probability, and
    ``search_object_motion`` fits that rigid motion (object-weighted, ``fbi_learn.rigid.rigid_fit``)
    instead of the learnt-weighted affine one. Training then needs ``data/point_segment``; inference does not."""
    rigid_icp_iters: int = 20
    """ICP iterations of ``rigid_object_flow`` (nearest object point of P(t), trimmed at 1 cm), from the
    rigid fit of the predicted flow."""
    segment_weight: float = 1.0
    """Weight of the object segmentation's BCE loss (``rigid_object_flow``)."""
    threshold: float = 0.5
    """Contact probability above which a keypoint counts as in contact (runs without calibration)."""
    calibrate: bool = True
    """At the end of ``fit``, choose each prediction's threshold to maximise contact F1 on the training
    episodes (written to calibration.json; eval and vision-only use it). False: ``threshold`` everywhere."""
    cache_neighbours: bool = True
    """Find the nearest-neighbour indices that depend on a window's data alone (the flow embedding's
    points, each point's nearest keypoints, the PC->Tactile search and the search on the GT flow) once
    per window, in the first training or validation batch that holds it, and keep them: the same
    indices, found once. About 80 kB per window at Shadow sizes; False searches at every step."""
    calibration_windows: int = 1000
    """At most this many training windows (evenly spaced) choose the thresholds: inference over all of
    them would cost as much as a long validation."""

    def __post_init__(self) -> None:
        for name in ("flow_knn", "flow_width", "input_hidden", "embed_dim", "search_knn", "search_dim",
                     "search_heads", "search_mix_stride", "search_radius", "tactile_weight", "pos_weight",
                     "calibration_windows", "rigid_icp_iters", "segment_weight"):
            _positive(f"flow2tactile.{name}", getattr(self, name))
        if self.search_layers < 0:
            raise ValueError(f"config field 'flow2tactile.search_layers' must be >= 0, got {self.search_layers!r}")
        if self.search_dim % self.search_heads:
            raise ValueError("config field 'flow2tactile.search_heads' must divide flow2tactile.search_dim")
        if self.chamfer_weight < 0 or self.epe_weight < 0 or self.chamfer_weight + self.epe_weight == 0:
            raise ValueError("config fields 'flow2tactile.chamfer_weight' / 'epe_weight' must be >= 0, not both 0")
        if not 0.0 <= self.search_on_predicted <= 1.0:
            raise ValueError("config field 'flow2tactile.search_on_predicted' must be in [0, 1]")
        _choice("flow2tactile.tactile_loss", self.tactile_loss, TACTILE_LOSSES)
        _choice("flow2tactile.flow_start", self.flow_start, FLOW_STARTS)
        if not 0.0 < self.threshold < 1.0:
            raise ValueError("config field 'flow2tactile.threshold' must be in (0, 1)")


@dataclass
class TrainConfig:
    """Optimisation schedule (step based, so resume is exact)."""

    steps: int = 3000
    """Optimiser steps of the run."""
    batch_size: int = 64
    """Windows per step (the global batch: split across processes under torchrun)."""
    lr: float = 1e-4
    """AdamW learning rate after warm-up."""
    weight_decay: float = 1e-6
    """AdamW weight decay."""
    warmup_steps: int = 100
    """Steps of linear learning-rate warm-up."""
    lr_schedule: str = "constant"
    """After the warm-up: "constant" (a resumed run with more steps is then the longer run itself) or
    "cosine" (half a cosine from ``lr`` to 0 at ``steps``, as diffusion_policy trains; it depends on
    ``steps``, so a run resumed with other ``steps`` follows another curve from there)."""
    grad_clip: float = 1.0
    """Gradient-norm clip (0: none)."""
    ema_decay: float = 0.999
    """EMA decay, warmed up as min(decay, (1 + step) / (10 + step))."""
    log_every: int = 10
    """Steps between training-loss logs (and non-finite checks)."""
    val_every: int = 250
    """Steps between validations of the EMA weights."""
    val_batches: int = 4
    """Validation batches (fixed windows, fixed noise)."""
    ckpt_every: int = 500
    """Steps between checkpoints."""
    prefetch: bool = True
    """On a GPU, assemble and copy the next batch in a background thread while this one trains (the same
    batches; off: in line, as a debugger may want). On a CPU batches are always made in line: there the
    thread gained nothing measurable on 2 cores and competes with torch's own threads (docs/benchmarks.md)."""
    precision: str = "fp32"
    """Arithmetic of the matrix products of a training step on a GPU: "fp32" (IEEE float32, as every
    result in docs/ was measured), "tf32" (float32 products on TF32 tensor cores: inputs rounded to a
    10-bit mantissa, float32 sums), "bf16" (autocast: products in bfloat16; weights, optimiser state,
    solves, reductions and losses in float32). On a CPU a step is always float32."""
    compile: bool = False
    """``torch.compile`` the model's pure-torch parts (its ``COMPILED_PARTS``) for the run: fused kernels,
    the same arithmetic to float rounding, weights and checkpoints unchanged; the first steps (and each
    new batch shape: validation, calibration) pay for the compilation, a minute or more."""
    cuda_graph: bool = False
    """On a GPU, capture the whole training step (targets, loss, backward, clip, AdamW, EMA) once as a CUDA
    graph and replay it (``fbi_learn.step``): one launch a step instead of hundreds, the same arithmetic to
    float rounding. A step that cannot be captured runs eagerly, with one line saying why; off on a CPU
    and in data-parallel runs."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "lr", "log_every", "val_every", "val_batches", "ckpt_every"):
            _positive(f"train.{name}", getattr(self, name))
        if self.warmup_steps < 0 or self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError("config fields 'train.warmup_steps', 'weight_decay', 'grad_clip' must be >= 0")
        _choice("train.precision", self.precision, PRECISIONS)
        _choice("train.lr_schedule", self.lr_schedule, LR_SCHEDULES)
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"config field 'train.ema_decay' must be in [0, 1), got {self.ema_decay}")


#: fields added after runs were first saved, with the value a saved run without them was trained
#: with (``RunConfig.load`` fills them in; new configs take the dataclass default)
SAVED_BEFORE: dict[str, Any] = {"flow2tactile.flow_keypoints": False, "flow2tactile.rigid_object_flow": False}


@dataclass
class RunConfig:
    """Everything one ``fbi-learn fit`` run needs besides the data path."""

    model: str = "policy"
    """``policy`` (the visuotactile shortcut policy) or ``flow2tactile``."""
    seed: int = 0
    """Seed of the run: initialisation, batches and noise are functions of (seed, step)."""
    data: DataConfig = field(default_factory=DataConfig)
    """Windows read from the store."""
    gen: GenerativeConfig = field(default_factory=GenerativeConfig)
    """How the velocity / noise network is trained and sampled (shared by both models)."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    """The visuotactile shortcut policy."""
    flow2tactile: Flow2TactileConfig = field(default_factory=Flow2TactileConfig)
    """Flow2Tactile: shortcut flow model + transformer search module."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """The optimisation schedule (step based, so resume is exact)."""

    def __post_init__(self) -> None:
        _choice("model", self.model, MODELS)

    @property
    def segment_needed(self) -> bool:
        """Whether the model reads the store's ``point_segment``."""
        return self.flow2tactile.rigid_object_flow if self.model == "flow2tactile" else self.policy.uses_segment

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "") -> RunConfig:
        return load_config(cls, d, source)

    @classmethod
    def load(cls, path: str | Path) -> RunConfig:
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read config {path}: {e}") from None
        for key, old in SAVED_BEFORE.items():  # a run saved before a field existed keeps its old behaviour
            section, name = key.split(".")
            if isinstance(d.get(section), dict):
                d[section].setdefault(name, old)
        return cls.from_dict(d, str(path))


#: Built-in partial configs, usable as ``--config NAME``.
@dataclass(frozen=True)
class EvalConfig:
    """``fbi-learn eval``'s settings; the defaults of :func:`fbi_learn.evaluate.evaluate` and
    :func:`fbi_learn.closed_loop.closed_loop` too."""

    batch_size: int = 64
    """Held-out windows per forward pass."""
    episodes: int = 20
    """Closed-loop episodes per seed (with --env)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Closed-loop evaluation seeds (with --env): each its own range of env seeds, disjoint from the demos'."""
    action_steps: int | None = None
    """Actions run per prediction in closed loop (with --env), the first of each predicted chunk: 1 re-plans at
    every control step. Unset: the run's ``data.n_action_steps``. Training does not depend on it."""
    workers: int = 1
    """Closed-loop processes (with --env), each running (object, seed) blocks of episodes with one torch
    thread: the same episodes and observations as one process."""

    def __post_init__(self) -> None:
        if self.action_steps is not None and self.action_steps < 1:
            raise ValueError(f"EvalConfig.action_steps must be >= 1, got {self.action_steps}")
        if self.workers < 1:
            raise ValueError(f"EvalConfig.workers must be >= 1, got {self.workers}")


@dataclass(frozen=True)
class BenchConfig:
    """``fbi-learn bench``'s settings; the defaults of :func:`fbi_learn.bench.bench` and
    :func:`fbi_learn.bench.make_untrained_runs` too."""

    warmup: int = 20
    """Untimed batch-1 calls before each component is timed."""
    iters: int = 100
    """Timed batch-1 calls per component (the table gives their median and mean)."""
    preset: str = "paper"
    """Preset or JSON file of the untrained runs --make-untrained writes."""


PRESETS: dict[str, dict[str, Any]] = {
    # DP3-sized networks (NOTES §5): point MLP 64-128-256 -> 64, state 64-64, U-Net 512/1024/2048.
    "paper": {
        "policy": {"point_hidden": [64, 128, 256], "visual_out": 64, "state_hidden": [64, 64], "state_out": 64,
                   "tactile_hidden": [256, 128, 128], "tactile_out": 64, "fusion_tokens": 4, "fusion_heads": 4,
                   "unet_dims": [512, 1024, 2048], "embed_dim": 128},
        "flow2tactile": {"flow_width": 128, "search_dim": 64, "search_knn": 16, "flow_knn": 16},
        "train": {"batch_size": 128, "lr": 1e-4, "steps": 50000, "val_every": 1000, "ckpt_every": 1000},
    },
    # The dataclass defaults (Simple-DP3 sized): what ``fbi-learn fit`` runs without --config where a GPU is present.
    "default": {},
    # What ``fbi-learn fit`` runs without --config where no GPU is present (``CPU_PRESET``): networks between
    # tiny and default, a small batch and few steps, so that the README's fit takes minutes on a 2-core CPU.
    "cpu": {
        "policy": {"point_hidden": [32, 64, 128], "visual_out": 64, "state_hidden": [64, 64], "state_out": 64,
                   "tactile_hidden": [64, 64, 64], "tactile_out": 64, "unet_dims": [64, 128, 256], "embed_dim": 64},
        "flow2tactile": {"flow_width": 32, "embed_dim": 32, "search_dim": 32, "search_heads": 4,
                         "flow_knn": 8, "search_knn": 8, "calibration_windows": 300},
        "train": {"batch_size": 8, "lr": 1e-3, "warmup_steps": 20, "steps": 300, "log_every": 10,
                  "val_every": 100, "ckpt_every": 100, "val_batches": 2},
    },
    # Trains in seconds on a laptop CPU: smoke runs and tests. Flow2Tactile's per-point input networks are 16
    # wide without LayerNorm and its searches attend with one head (docs/benchmarks.md: 2.4x faster than
    # 64 wide / 2 heads / LayerNorm; held-out F1 on the medium table's demos within 0.02 for the flow
    # search, higher for PC->Tactile); their keypoint mixing attends to every fourth keypoint (a tenth off
    # a step, F1 within one seed's noise).
    "tiny": {
        "policy": {"point_hidden": [16, 16, 32], "visual_out": 16, "state_hidden": [16, 16], "state_out": 16,
                   "tactile_hidden": [16, 16, 16], "tactile_out": 16, "fusion_tokens": 2, "fusion_heads": 2,
                   "unet_dims": [16, 32], "embed_dim": 16, "n_groups": 4},
        "flow2tactile": {"flow_width": 16, "input_hidden": 16, "embed_dim": 16, "search_dim": 16,
                         "search_heads": 1, "flow_knn": 4, "search_knn": 8, "search_mix_stride": 4},
        "train": {"batch_size": 8, "lr": 1e-3, "warmup_steps": 5, "steps": 100, "log_every": 5,
                  "val_every": 50, "ckpt_every": 50},
    },
}


#: the preset ``fbi-learn fit`` takes without ``--config`` on a machine without a GPU
CPU_PRESET = "cpu"


def default_preset(gpu: bool) -> str | None:
    """The preset of a ``fit`` without ``--config``: the dataclass defaults (None) where a GPU is present,
    else :data:`CPU_PRESET` (say so with :func:`cpu_preset_note`)."""
    return None if gpu else CPU_PRESET


def cpu_preset_note(cfg: RunConfig) -> str:
    """The one line ``fit`` prints when it took :data:`CPU_PRESET` by itself (``cfg``: the run's config,
    overrides applied)."""
    return (f"no GPU: using the '{CPU_PRESET}' preset (batch {cfg.train.batch_size}, {cfg.train.steps} steps, "
            "smaller networks); pass --config default to override")


def make_config(config_file: str | Path | None = None, overrides: list[str] | None = None,
                base: RunConfig | None = None, **top: Any) -> RunConfig:
    """Defaults (or ``base``, e.g. a saved run's config), then ``config_file`` (a JSON file, partial
    allowed, or a :data:`PRESETS` name), then ``overrides``, then the non-None ``top`` keys
    (``model``, ``seed``)."""
    d = (base or RunConfig()).to_dict()
    if config_file is not None:
        if str(config_file) in PRESETS:
            file_d = PRESETS[str(config_file)]
        else:
            try:
                file_d = json.loads(Path(config_file).read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise ValueError(f"cannot read config {config_file}: {e}") from None
        d = _merge(d, file_d, "")
    d = apply_overrides(d, overrides or [])
    for k, v in top.items():
        if v is not None:
            d[k] = v
    return RunConfig.from_dict(d)


def _merge(base: dict[str, Any], new: dict[str, Any], prefix: str) -> dict[str, Any]:
    out = dict(base)
    for k, v in new.items():
        if k not in base:
            raise ValueError(f"unknown config field '{prefix}{k}'")
        out[k] = _merge(base[k], v, f"{prefix}{k}.") if isinstance(base[k], dict) and isinstance(v, dict) else v
    return out
