"""ScanNet25k intrinsics files: a ScanNet 4x4 is read, a K the camera cannot represent is refused
naming the file."""

import json

import numpy as np
import pytest
from PIL import Image

from sufleca.data.scannet25k import ScanNet25k
from sufleca.errors import InputError

SCANNET_K = "577.87 0 319.5 0\n0 577.87 239.5 0\n0 0 1 0\n0 0 0 1\n"  # ScanNet's intrinsics_color.txt form


def one_frame(root, intrinsics: str):
    d = root / "Images" / "scene0000_00"
    for sub in ("color", "finetuned_depth", "roca_sam_masks", "pose"):
        (d / sub).mkdir(parents=True)
    Image.fromarray(np.zeros((480, 640, 3), np.uint8)).save(d / "color" / "0.jpg")
    Image.fromarray(np.full((480, 640), 1500, np.uint16)).save(d / "finetuned_depth" / "0.png")
    Image.fromarray(np.zeros((480, 640), np.uint8)).save(d / "roca_sam_masks" / "0.png")
    np.savetxt(d / "pose" / "0.txt", np.eye(4))
    (d / "intrinsics_color.txt").write_text(intrinsics)
    (root / "Dataset").mkdir()
    (root / "Dataset" / "roca_per_frame.json").write_text(json.dumps({"scene0000_00/color/0.jpg": []}))
    data = ScanNet25k(root)
    return data, data.frames[0]


def test_scannet_4x4_intrinsics_are_read(tmp_path):
    data, ref = one_frame(tmp_path, SCANNET_K)
    cam = data.load(ref).camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (577.87, 577.87, 319.5, 239.5, 640, 480)


@pytest.mark.parametrize("text, needle", [
    (SCANNET_K.replace("577.87 0 319.5", "577.87 3 319.5"), r"K\[0\]\[1\] \(skew\) = 3"),
    ("577.87 0 319.5\n0 577.87 239.5\n0 0 2\n", r"K last row = \(0, 0, 2\)"),
])
def test_skewed_or_scaled_intrinsics_are_refused_naming_the_file(tmp_path, text, needle):
    data, ref = one_frame(tmp_path, text)
    with pytest.raises(InputError, match=f"intrinsics: .*scene0000_00/intrinsics_color.txt: {needle}") as info:
        data.load(ref)
    assert "\n" not in str(info.value)
