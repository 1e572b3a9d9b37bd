"""The interface every dense featuriser implements (feature models, test doubles, baselines).

A featuriser resizes the whole image to ``input_size`` x ``input_size`` (per-axis scale, as the
release does), computes an L2-normalised descriptor map at its own output resolution, and reads
descriptors at image pixels by bilinear interpolation followed by renormalisation.

``inputs`` says what a featuriser reads: ``"rgb"`` (the colour image only) or ``"rgbn"`` (the colour
image plus the camera-frame surface normals of its depth, ``geometry.normals.model_input_normals``,
stacked as three more input channels). Every method takes ``depth`` / ``camera`` (per image); an
``rgb`` featuriser ignores them, an ``rgbn`` one refuses to run without them.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError
from ..geometry.normals import model_input_normals
from ..types import Camera

INPUTS = ("rgb", "rgbn")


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


def normals_to_tensor(depths: Sequence[np.ndarray] | np.ndarray, cameras: Sequence[Camera], size: int,
                      device: torch.device | str = "cpu") -> torch.Tensor:
    """(B,3,size,size) float32 camera-frame normals (``model_input_normals``), 0 where undefined.

    depths: B depth maps (H_b,W_b) metres (0 = invalid), one per image; cameras: their intrinsics.
    """
    if len(depths) != len(cameras):
        raise InputError(f"depth: {len(depths)} depth maps for {len(cameras)} cameras")
    maps = [np.nan_to_num(model_input_normals(d, c, size), nan=0.0) for d, c in zip(depths, cameras)]
    return torch.from_numpy(np.stack(maps)).to(device).permute(0, 3, 1, 2).contiguous()


def model_inputs(featurizer: DenseFeaturizer, images: np.ndarray, depths: Any = None,
                 cameras: Any = None) -> torch.Tensor:
    """The input tensor of ``featurizer``: (B,3,S,S) RGB in [0,1] (``images_to_tensor``), followed
    by (B,3,S,S) normals (``normals_to_tensor``) when ``featurizer.inputs == "rgbn"``.

    images: (B,H,W,3) or (H,W,3) uint8; depths: (B,H,W) / (H,W) or a list of B maps; cameras: a
    ``Camera`` or B of them. An ``rgbn`` featuriser without depth or camera is an ``InputError``.
    """
    x = images_to_tensor(images, featurizer.input_size, featurizer.device)
    if featurizer.inputs == "rgb":
        return x
    if depths is None or cameras is None:
        raise InputError(f"feature model {featurizer.weights_hash} reads depth (inputs 'rgbn'): "
                         f"pass the depth map and the camera of each image")
    if isinstance(cameras, Camera):
        cameras = [cameras]
    if isinstance(depths, np.ndarray) and depths.ndim == 2:
        depths = [depths]
    if len(cameras) != x.shape[0]:
        raise InputError(f"depth: {len(cameras)} cameras for {x.shape[0]} images")
    return torch.cat([x, normals_to_tensor(list(depths), list(cameras), featurizer.input_size, x.device)], dim=1)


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
    ``device`` (torch device the computation runs on); ``inputs`` (``"rgb"`` unless the
    implementation reads depth, see the module docstring).
    """

    dim: int
    input_size: int
    weights_hash: str
    device: torch.device
    inputs: str = "rgb"

    @abc.abstractmethod
    def feature_maps(self, images: np.ndarray, depths: Any = None, cameras: Any = None) -> torch.Tensor:
        """(B,H,W,3) uint8 -> (B,dim,h,w) float32 L2-normalised over dim, covering each whole image.

        depths / cameras: each image's depth map (metres) and intrinsics (``model_inputs``), read
        only by ``rgbn`` featurisers."""

    def featurize_points(self, image: np.ndarray, pixels: np.ndarray, *,
                         crop_mask: np.ndarray | None = None, crop_margin: float = 0.15,
                         depth: np.ndarray | None = None, camera: Camera | None = None) -> np.ndarray:
        """Descriptors (N,dim) float32, unit rows, at pixels (N,2) (u, v) of one (H,W,3) image.

        With ``crop_mask`` (H,W) bool, only the square crop around the mask (``square_crop_box``)
        is featurised, so a small object fills the model's input; pixels stay in image coordinates.
        depth (H,W) metres and camera: the image's, for ``rgbn`` featurisers (cropped alike).
        """
        image = np.asarray(image)
        pixels = np.asarray(pixels, dtype=np.float64)
        if crop_mask is not None:
            x0, y0, side = square_crop_box(crop_mask, crop_margin)
            image = crop_padded(image, x0, y0, side)
            pixels = pixels - np.array([x0, y0], dtype=np.float64)
            if self.inputs != "rgb" and depth is not None and camera is not None:
                depth = crop_padded(np.asarray(depth, dtype=np.float32), x0, y0, side)
                camera = camera.cropped(x0, y0, side, side)
        H, W = image.shape[:2]
        with torch.no_grad():
            fmap = self.feature_maps(image, depth, camera)[0]
            return sample_feature_map(fmap, pixels, W, H).cpu().numpy()

    def featurize(self, image: np.ndarray, depth: np.ndarray | None = None,
                  camera: Camera | None = None) -> np.ndarray:
        """Full-resolution descriptors (H,W,dim) float32, unit norm (bilinear upsample, renormalise)."""
        H, W = np.asarray(image).shape[:2]
        with torch.no_grad():
            fmap = self.feature_maps(image, depth, camera)
            up = F.interpolate(fmap, size=(H, W), mode="bilinear", align_corners=False)
            return F.normalize(up, dim=1)[0].permute(1, 2, 0).contiguous().cpu().numpy()
