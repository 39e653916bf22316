"""Where the object must go: the rigid motion from its visible points to the goal cloud.

The cloud policy's optional goal input (``policy.object_goal``; docs/learning.md says why): the
object's points of P(t) (``point_segment`` 0, as Flow2Tactile's rigid object flow picks them) are
fitted onto the goal cloud by ICP (:func:`fbi_learn.rigid.rigid_icp`), started from the
centroids' offset. A partial view fitted onto the whole goal surface lands where the visible part
will be at the goal, so the motion carries no bias from what the camera sees. For a symmetric object
the fit finds the nearest symmetric pose: the task's goals must stay within half the symmetry
(``InHandConfig.goal_angle``, 0.75 rad for the cube).
"""

from __future__ import annotations

import torch

from .rigid import rigid_icp

#: features of :func:`object_to_goal`: the visible centroid's displacement (cm) and two columns of R
N_FEATURES = 9
#: ICP steps and the largest pair distance (m) of the fit
ICP_ITERS, ICP_TRIM = 12, 0.015


@torch.no_grad()
def object_to_goal(cloud: torch.Tensor, segment: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``cloud (B, N, 3)`` m of P(t), its ``segment (B, N)`` and the ``goal (B, M, 3)`` m cloud ->
    ``(B, 9)``: how far the object's visible centroid moves to its goal (cm, world frame) and the first
    two columns of the rotation that takes it there. A frame with no object point gives zeros and I."""
    cloud, goal = cloud.float(), goal.float()
    w0 = (segment == 0).float()
    n0 = w0.sum(1, keepdim=True)
    c0 = (cloud * w0[..., None]).sum(1) / n0.clamp(min=1.0)
    start = (goal.mean(1) - c0)[:, None].expand_as(cloud).contiguous()
    rot, t = rigid_icp(cloud.contiguous(), goal.contiguous(), w0, torch.ones(goal.shape[:2], device=goal.device),
                       start, ICP_ITERS, ICP_TRIM)
    seen = (n0 > 0).float()
    moved = ((c0[:, None, :] * rot).sum(-1) + t - c0) * seen
    rot = seen[..., None] * rot + (1 - seen[..., None]) * torch.eye(3, device=rot.device)
    return torch.cat([100.0 * moved, rot[:, :, 0], rot[:, :, 1]], dim=-1)
