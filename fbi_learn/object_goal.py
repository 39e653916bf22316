"""Where the object must go: the rigid motion from its visible points to the goal cloud.

The cloud policy's optional goal input (``policy.object_goal``; docs/learning.md says why): the
object's points of P(t) (``point_segment`` 0, as Flow2Tactile's rigid object flow picks them) are
fitted onto the goal cloud by ICP (:func:`fbi_learn.rigid.rigid_icp`), started from the
centroids' offset. A partial view fitted onto the whole goal surface lands where the visible part
will be at the goal, so the motion carries no bias from what the camera sees. For a symmetric object
the fit finds the nearest symmetric pose: the task's goals must stay within half the symmetry
(``InHandConfig.goal_angle``, 0.75 rad for the cube).

``policy.object_goal_truth`` trains on the same features made from the true poses
(:func:`true_object_to_goal`) and runs on the fit: a policy trained on noisy object estimates learns a
blurred response that exact inputs do not repair, while one trained on exact ones tolerates a few mm
of estimate error in closed loop (docs/results.md, "How precisely push needs the object").
"""

from __future__ import annotations

import math

import torch

from fbi_data.rotation import quat_to_matrix, rodrigues

from .rigid import rigid_icp

#: features of :func:`object_to_goal`: the visible centroid's displacement (cm) and two columns of R
N_FEATURES = 9
#: ICP steps and the largest pair distance (m) of the fit
ICP_ITERS, ICP_TRIM = 12, 0.015
#: initial turns (rad) about the world z axis (the palm normal) the fit starts from, one ICP each
START_YAWS = tuple(math.radians(a) for a in (-40.0, -20.0, 0.0, 20.0, 40.0))
#: fits whose mean residual is within this factor (plus TIE_ABS m) of the best count as ties; the smallest turn wins
TIE_FACTOR, TIE_ABS = 1.15, 2e-4


def _features(c0: torch.Tensor, rot: torch.Tensor, t: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
    """(B, 9) of the motion ``x -> rot x + t`` applied to the visible centroid ``c0 (B, 3)`` m; zeros and I
    where ``seen (B, 1)`` is 0."""
    moved = ((c0[:, None, :] * rot).sum(-1) + t - c0) * seen
    rot = seen[..., None] * rot + (1 - seen[..., None]) * torch.eye(3, device=rot.device)
    return torch.cat([100.0 * moved, rot[:, :, 0], rot[:, :, 1]], dim=-1)


def _visible_centroid(cloud: torch.Tensor, segment: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    w0 = (segment == 0).float()
    n0 = w0.sum(1, keepdim=True)
    return (cloud * w0[..., None]).sum(1) / n0.clamp(min=1.0), w0, (n0 > 0).float()


@torch.no_grad()
def true_object_to_goal(cloud: torch.Tensor, segment: torch.Tensor, object_pose: torch.Tensor,
                        goal_pose: torch.Tensor) -> torch.Tensor:
    """:func:`object_to_goal`'s features from the true poses instead of a fit: ``object_pose``,
    ``goal_pose (B, 7)`` m + w-x-y-z give the motion ``T_goal T_object^-1`` that takes the object to its
    goal, applied to the same visible centroid of ``cloud (B, N, 3)`` m (``policy.object_goal_truth``)."""
    cloud, object_pose, goal_pose = cloud.float(), object_pose.float(), goal_pose.float()
    c0, _, seen = _visible_centroid(cloud, segment)
    rot = quat_to_matrix(goal_pose[:, 3:]) @ quat_to_matrix(object_pose[:, 3:]).transpose(1, 2)
    t = goal_pose[:, :3] - (rot @ object_pose[:, :3, None])[..., 0]
    return _features(c0, rot, t, seen)


@torch.no_grad()
def rigid_fit_to_goal(cloud: torch.Tensor, segment: torch.Tensor, goal: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The rigid motion ``x -> rot x + t`` that fits the object's visible points of ``cloud (B, N, 3)`` m
    (``segment (B, N)`` 0) onto the ``goal (B, M, 3)`` m cloud: ``(c0 (B, 3) m, rot (B, 3, 3), t (B, 3) m,
    seen (B, 1))``, with ``c0`` the visible centroid and ``seen`` 0 for a frame without object points (its
    motion is then meaningless).

    One ICP per start of :data:`START_YAWS` (the visible points turned about their centroid and moved onto
    the goal's centroid), all in one batch; the fit with the lowest mean residual wins, and among near-ties
    the smallest rotation. A single start from the centroids' offset stopped in the nearest local minimum:
    on 20 reorientation goals (17 to 43 degrees) its rotation was 17.9 degrees off at the median and 42 at the
    90th percentile; the five starts give 7.7 and 13.4 (a cube's symmetric poses fit alike, and the task's
    goal is the smallest turn), and the position 1.3 against 2.0 mm (docs/learning.md)."""
    cloud, goal = cloud.float(), goal.float()
    c0, w0, seen = _visible_centroid(cloud, segment)
    b, n, k = cloud.shape[0], cloud.shape[1], len(START_YAWS)
    turns = rodrigues(torch.tensor([[0.0, 0.0, a] for a in START_YAWS], device=cloud.device))  # (k, 3, 3)
    start = torch.einsum("kij,bnj->kbni", turns, cloud - c0[:, None]) + goal.mean(1)[None, :, None] - cloud[None]
    rep = lambda x: x[None].expand(k, *x.shape).reshape(k * b, *x.shape[1:]).contiguous()  # noqa: E731
    p0, p1, w = rep(cloud), rep(goal), rep(w0)
    rot, t = rigid_icp(p0, p1, w, torch.ones(p1.shape[:2], device=goal.device), start.reshape(k * b, n, 3).contiguous(),
                       ICP_ITERS, ICP_TRIM)
    dist = torch.cdist(torch.einsum("bij,bnj->bni", rot, p0) + t[:, None], p1).min(-1).values
    residual = ((dist * w).sum(1) / w.sum(1).clamp(min=1.0)).view(k, b)
    angle = torch.arccos(((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)).view(k, b)
    tie = residual <= TIE_FACTOR * residual.min(0).values[None] + TIE_ABS
    best = torch.where(tie, angle, torch.full_like(angle, 10.0)).argmin(0)
    pick = torch.arange(b, device=cloud.device)
    return c0, rot.view(k, b, 3, 3)[best, pick], t.view(k, b, 3)[best, pick], seen


@torch.no_grad()
def object_to_goal(cloud: torch.Tensor, segment: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``cloud (B, N, 3)`` m of P(t), its ``segment (B, N)`` and the ``goal (B, M, 3)`` m cloud ->
    ``(B, 9)``: how far the object's visible centroid moves to its goal (cm, world frame) and the first
    two columns of the rotation that takes it there (:func:`rigid_fit_to_goal`). A frame with no object
    point gives zeros and I."""
    return _features(*rigid_fit_to_goal(cloud, segment, goal))
