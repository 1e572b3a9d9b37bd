"""The interface every dense featuriser implements (feature models, test doubles, baselines).

A featuriser resizes the whole image to ``input_size`` x ``input_size`` (per-axis scale, as the
release does), computes an L2-normalised descriptor map at its own output resolution, and reads
descriptors at image pixels by bilinear interpolation followed by renormalisation.
"""

from __future__ import annotations

import abc

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError


def images_to_tensor(images: np.ndarray, size: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(B,H,W,3) or (H,W,3) uint8 RGB -> (B,3,size,size) float32 in [0,1], bilinear resize."""
    arr = np.asarray(images)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise InputError(f"image: expected (B,)H,W,3 uint8, got shape {arr.shape} dtype {arr.dtype}")
    x = torch.from_numpy(np.ascontiguousarray(arr)).to(device).permute(0, 3, 1, 2).float() / 255.0
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return x


def sample_feature_map(fmap: torch.Tensor, pixels: np.ndarray, width: int, height: int) -> torch.Tensor:
    """Bilinear read of a descriptor map at image pixels, renormalised.

    fmap: (D,h,w) descriptors covering the whole image (any resolution); pixels: (N,2) as (u, v) in
    the original ``width`` x ``height`` image, pixel centres at integer coordinates.
    Returns (N,D) float32 with unit rows.
    """
    pix = torch.as_tensor(np.asarray(pixels, dtype=np.float32), device=fmap.device)
    if pix.ndim != 2 or pix.shape[1] != 2:
        raise InputError(f"pixels: expected (N,2), got {tuple(pix.shape)}")
    if pix.shape[0] == 0:
        return torch.zeros((0, fmap.shape[0]), dtype=torch.float32, device=fmap.device)
    # align_corners=False: normalised -1 is the left edge of pixel 0, +1 the right edge of W-1
    gx = (pix[:, 0] + 0.5) / width * 2 - 1
    gy = (pix[:, 1] + 0.5) / height * 2 - 1
    grid = torch.stack([gx, gy], dim=-1)[None, None]  # (1,1,N,2)
    out = F.grid_sample(fmap[None].float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return F.normalize(out[0, :, 0].T, dim=1)


class DenseFeaturizer(abc.ABC):
    """Dense descriptor interface.

    Attributes every implementation sets: ``dim`` (descriptor size), ``input_size`` (the square
    side images are resized to), ``weights_hash`` (hex digest identifying the weights; keys caches),
    ``device`` (torch device the computation runs on).
    """

    dim: int
    input_size: int
    weights_hash: str
    device: torch.device

    @abc.abstractmethod
    def feature_maps(self, images: np.ndarray) -> torch.Tensor:
        """(B,H,W,3) uint8 -> (B,dim,h,w) float32 L2-normalised over dim, covering each whole image."""

    def featurize_points(self, image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
        """Descriptors (N,dim) float32, unit rows, at pixels (N,2) (u, v) of one (H,W,3) image."""
        H, W = np.asarray(image).shape[:2]
        with torch.no_grad():
            fmap = self.feature_maps(image)[0]
            return sample_feature_map(fmap, pixels, W, H).cpu().numpy()

    def featurize(self, image: np.ndarray) -> np.ndarray:
        """Full-resolution descriptors (H,W,dim) float32, unit norm (bilinear upsample, renormalise)."""
        H, W = np.asarray(image).shape[:2]
        with torch.no_grad():
            fmap = self.feature_maps(image)
            up = F.interpolate(fmap, size=(H, W), mode="bilinear", align_corners=False)
            return F.normalize(up, dim=1)[0].permute(1, 2, 0).contiguous().cpu().numpy()
