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


def square_crop_box(mask: np.ndarray, margin: float = 0.15) -> tuple[int, int, int]:
    """Square box ``(x0, y0, side)`` around the True pixels of ``mask`` (H,W), grown by ``margin``
    of its side on each side; it may extend past the image (``crop_padded`` pads with zeros)."""
    v, u = np.nonzero(np.asarray(mask, dtype=bool))
    if u.size == 0:
        raise InputError("mask: no pixel to crop around")
    cx, cy = (u.min() + u.max()) / 2, (v.min() + v.max()) / 2
    side = int(np.ceil(max(u.max() - u.min(), v.max() - v.min()) + 1) * (1 + 2 * margin))
    side = max(side, 8)
    return int(np.floor(cx - side / 2 + 0.5)), int(np.floor(cy - side / 2 + 0.5)), side


def crop_padded(image: np.ndarray, x0: int, y0: int, side: int) -> np.ndarray:
    """The ``side`` x ``side`` window of ``image`` (H,W,...) at (x0, y0), zero-padded outside."""
    H, W = image.shape[:2]
    out = np.zeros((side, side) + image.shape[2:], dtype=image.dtype)
    xs0, ys0 = max(x0, 0), max(y0, 0)
    xs1, ys1 = min(x0 + side, W), min(y0 + side, H)
    if xs1 > xs0 and ys1 > ys0:
        out[ys0 - y0:ys1 - y0, xs0 - x0:xs1 - x0] = image[ys0:ys1, xs0:xs1]
    return out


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

    def featurize_points(self, image: np.ndarray, pixels: np.ndarray,
                         crop_mask: np.ndarray | None = None, crop_margin: float = 0.15) -> np.ndarray:
        """Descriptors (N,dim) float32, unit rows, at pixels (N,2) (u, v) of one (H,W,3) image.

        With ``crop_mask`` (H,W) bool, only the square crop around the mask (``square_crop_box``)
        is featurised, so a small object fills the model's input; pixels stay in image coordinates.
        """
        image = np.asarray(image)
        pixels = np.asarray(pixels, dtype=np.float64)
        if crop_mask is not None:
            x0, y0, side = square_crop_box(crop_mask, crop_margin)
            image = crop_padded(image, x0, y0, side)
            pixels = pixels - np.array([x0, y0], dtype=np.float64)
        H, W = image.shape[:2]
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
