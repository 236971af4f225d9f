"""A test backbone that is invariant to nothing (shared by the in-plane and novel-view search tests)."""

import torch
from torch import nn


class PatchBackbone(nn.Module):
    """Each point's 5 x 5 colour patch (nearest pixels) of the crop: not invariant to image rotations, scale or
    foreshortening, so a search that finds the right view is the only way to match."""

    dim = 75

    def forward(self, images: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        B, S = images.shape[:2]
        x = images.float() / 255.0
        off = torch.arange(-2, 3)
        u = (uv[..., 0].round().long()[..., None, None] + off[None, :]).clamp(0, S - 1)  # [B, N, 1, 5]
        v = (uv[..., 1].round().long()[..., None, None] + off[:, None]).clamp(0, S - 1)  # [B, N, 5, 1]
        b = torch.arange(B)[:, None, None, None]
        return x[b, v, u].reshape(B, uv.shape[1], -1)
