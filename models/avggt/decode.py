"""From the network's poses to the object transform T, and back (conventions section 4).

Frames and units, per object (batched over B objects; V reference renders):
- P_0^W [B, 4, 4]: the crop camera, c2w in the world (metres).
- P_v^L [B, V, 4, 4]: the reference cameras, c2w in the asset's local frame.
- T = [R | t] diag(S, 1): local -> world. The crop camera in the rigid object frame is
  P_0^L = inv([R | t]) P_0^W, so that T = P_0^W inv(P_0^L) diag(S, 1).
- The network's frame (VGGT's convention) is the crop camera's: frame 0's extrinsic is
  the identity, frame v's pose is Q_v = inv(P_0^L) P_v^L, and translations are divided by
  `s_norm`, the mean distance of renders 2..V from render 1 (the normalisation of the
  render group's conditioning, so the network sees one unit everywhere).
- Decoding chains the predicted poses: P_0^L = P_1^L inv(Q^_1) Q^_0, which is exact for
  Q^ = Q and invariant to a rigid motion common to all predicted poses (the network
  need not output exactly the identity for frame 0).

Conditioning (vggt_spec.md section 8): two groups, each relative to its own first camera.
The crop alone is its own first camera, so it is encoded as the identity with its FoV
(its intrinsics only, paper: E_0^obj is unknown); the renders as E_v inv(E_1) with
translations over `s_norm`.
"""

from __future__ import annotations

import torch

from models.avggt.pose_encoding import decode_c2w, encode, invert_rigid


def render_scale(render_c2w: torch.Tensor) -> torch.Tensor:
    """[B, V, 4, 4] -> [B] mean distance of cameras 2..V from camera 1 (1 for V = 1)."""
    if render_c2w.shape[1] < 2:
        return torch.ones(render_c2w.shape[0], dtype=render_c2w.dtype, device=render_c2w.device)
    centres = render_c2w[:, :, :3, 3]
    return (centres[:, 1:] - centres[:, :1]).norm(dim=-1).mean(dim=1).clamp(min=1e-6)


def condition_encodings(crop_fov: torch.Tensor, render_c2w: torch.Tensor, render_fov: torch.Tensor) -> torch.Tensor:
    """Known-camera inputs [B, 1 + V, 9]: crop_fov [B, 2], render_c2w [B, V, 4, 4], render_fov [B, V, 2]."""
    b = render_c2w.shape[0]
    eye = torch.eye(4, dtype=render_c2w.dtype, device=render_c2w.device).expand(b, 1, 4, 4)
    rel = invert_rigid(render_c2w) @ render_c2w[:, :1]  # E_v inv(E_1), [B, V, 4, 4]
    rel = rel.clone()
    rel[..., :3, 3] = rel[..., :3, 3] / render_scale(render_c2w)[:, None, None]
    return torch.cat([encode(eye, crop_fov[:, None]), encode(rel, render_fov)], dim=1)


def split_transform(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """T [B, 4, 4] = [R | t] diag(S, 1) -> (rigid [R | t] [B, 4, 4], S [B, 3])."""
    A = T[:, :3, :3]
    S = A.norm(dim=1)  # column norms
    rigid = T.clone()
    rigid[:, :3, :3] = A / S[:, None, :]
    return rigid, S


def target_encodings(
    T: torch.Tensor, crop_c2w: torch.Tensor, crop_fov: torch.Tensor, render_c2w: torch.Tensor, render_fov: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The outputs a perfect network gives for the true T: (poses [B, 1 + V, 9], scale [B, 3])."""
    rigid, S = split_transform(T)
    crop_local = invert_rigid(rigid) @ crop_c2w  # P_0^L
    q = invert_rigid(crop_local)[:, None] @ render_c2w  # Q_v, c2w in the crop-camera frame
    b = T.shape[0]
    eye = torch.eye(4, dtype=T.dtype, device=T.device).expand(b, 1, 4, 4)
    w2c = invert_rigid(torch.cat([eye, q], dim=1)).clone()
    w2c[..., :3, 3] = w2c[..., :3, 3] / render_scale(render_c2w)[:, None, None]
    fov = torch.cat([crop_fov[:, None], render_fov], dim=1)
    return encode(w2c, fov), S


def decode_transform(
    poses: torch.Tensor, scale: torch.Tensor, crop_c2w: torch.Tensor, render_c2w: torch.Tensor
) -> torch.Tensor:
    """Predicted poses [B, 1 + V, >= 7] (frame 0 the crop, frame 1 the first render) and
    scale [B, 3] -> T [B, 4, 4] local -> world: T = P_0^W inv(P_1^L inv(Q^_1) Q^_0) diag(S, 1)."""
    s_norm = render_scale(render_c2w)
    pred = decode_c2w(poses[:, :2, :7])  # Q^_0, Q^_1
    pred = pred.clone()
    pred[..., :3, 3] = pred[..., :3, 3] * s_norm[:, None, None]
    crop_local = render_c2w[:, 0] @ invert_rigid(pred[:, 1]) @ pred[:, 0]
    diag = torch.diag_embed(torch.cat([scale, torch.ones_like(scale[:, :1])], dim=-1))
    return crop_c2w @ invert_rigid(crop_local) @ diag
