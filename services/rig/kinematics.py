"""Forward kinematics and linear blend skinning in torch (differentiable, batched over frames).

Conventions: quaternions are xyzw (glTF); rest rotations are identity, so a joint's rest local transform is the
translation from its parent (see :mod:`services.rig.rig`). Leading ``...`` dims are frames or batches.
"""
from __future__ import annotations

import torch


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyzw quaternions (normalised here) -> (..., 3, 3) rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def forward_kinematics(
    joints: torch.Tensor, parents: list[int], rotations: torch.Tensor, root_translation: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed joint frames.

    joints (J, 3) rest positions; parents length-J list with -1 at index 0 and parents[j] < j;
    rotations (..., J, 3, 3) local rotations; root_translation (..., 3) root displacement from rest.
    Returns (global_rot (..., J, 3, 3), global_pos (..., J, 3)).
    """
    J = joints.shape[0]
    offsets = joints.clone()
    idx = torch.as_tensor(parents[1:], dtype=torch.long)
    offsets[1:] = joints[1:] - joints[idx]
    rots, poss = [rotations[..., 0, :, :]], [joints[0] + root_translation]
    for j in range(1, J):
        p = parents[j]
        rots.append(rots[p] @ rotations[..., j, :, :])
        poss.append(poss[p] + (rots[p] @ offsets[j].unsqueeze(-1)).squeeze(-1))
    return torch.stack(rots, dim=-3), torch.stack(poss, dim=-2)


def skinning_transforms(
    joints: torch.Tensor, global_rot: torch.Tensor, global_pos: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rest-to-posed transform per joint: x' = R x + t with R = global_rot, t = global_pos - R @ joints.

    joints (J, 3); global_rot (..., J, 3, 3); global_pos (..., J, 3) -> (R (..., J, 3, 3), t (..., J, 3)).
    """
    t = global_pos - (global_rot @ joints.unsqueeze(-1)).squeeze(-1)
    return global_rot, t


def linear_blend_skinning(
    vertices: torch.Tensor, weights: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> torch.Tensor:
    """vertices (V, 3), weights (V, J), R (..., J, 3, 3), t (..., J, 3) -> posed vertices (..., V, 3)."""
    per_joint = torch.einsum("...jab,vb->...vja", R, vertices) + t.unsqueeze(-3)  # (..., V, J, 3)
    return torch.einsum("vj,...vja->...va", weights, per_joint)


def pose_vertices(
    vertices: torch.Tensor,
    weights: torch.Tensor,
    joints: torch.Tensor,
    parents: list[int],
    quaternions: torch.Tensor,
    root_translation: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """FK + LBS from quaternions: quaternions (..., J, 4) xyzw, root_translation (..., 3).

    Returns (posed vertices (..., V, 3), posed joint positions (..., J, 3)).
    """
    grot, gpos = forward_kinematics(joints, parents, quat_to_matrix(quaternions), root_translation)
    R, t = skinning_transforms(joints, grot, gpos)
    return linear_blend_skinning(vertices, weights, R, t), gpos
