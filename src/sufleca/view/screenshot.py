"""A picture of the live view, taken by a headless Chromium: ``python -m sufleca.view.screenshot
RESULT_DIR OUT.png``.

It starts the view on a free loopback port, loads it in ``browser.Browser``, waits for the 3D scene
to be drawn and settle, hides the page's pop-up notifications and saves the whole window. A PNG
larger than ``max_bytes`` is saved with a 256-colour palette instead. ``docs/images/view.png`` is
made with::

    sufleca demo --out demo_out
    python -m sufleca.view.screenshot demo_out docs/images/view.png
"""

from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import SuflecaError


def save_png_small(image: np.ndarray, path: str | Path, max_bytes: int = 300_000) -> Path:
    """Write an (H,W,3) uint8 image as PNG, with a 256-colour palette when the full-colour file
    would be larger than ``max_bytes``."""
    from PIL import Image

    im = Image.fromarray(np.asarray(image, np.uint8))
    buf = io.BytesIO()
    im.save(buf, format="PNG", optimize=True)
    if buf.tell() > max_bytes:
        buf = io.BytesIO()
        im.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(buf, format="PNG", optimize=True)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(buf.getvalue())
    return out


def take_screenshot(result: str | Path, out_png: str | Path, *, width: int = 1400, height: int = 860,
                    data_root: str | Path | None = None, timeout: float = 120.0) -> Path:
    """Screenshot of ``sufleca view RESULT_DIR`` (``data_root``: ``--data``) into ``out_png``."""
    from .browser import Browser
    from .server import start

    handle = start(result, host="127.0.0.1", port=0, data_root=data_root, verbose=False)
    try:
        with Browser(width, height) as browser:
            browser.open(handle.url)
            browser.wait_for_scene(timeout=timeout)
            browser.hide_notifications()
            time.sleep(0.5)
            return save_png_small(browser.screenshot(), out_png)
    finally:
        handle.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sufleca.view.screenshot",
                                     description="Screenshot of `sufleca view RESULT_DIR` in a headless Chromium.")
    parser.add_argument("result", metavar="RESULT_DIR")
    parser.add_argument("out", metavar="OUT.png")
    parser.add_argument("--width", type=int, default=1400)
    parser.add_argument("--height", type=int, default=860)
    parser.add_argument("--data", default=None, metavar="ROOT", help="the dataset of a predict run")
    args = parser.parse_args(argv)
    try:
        path = take_screenshot(args.result, args.out, width=args.width, height=args.height, data_root=args.data)
    except SuflecaError as exc:
        print(f"screenshot: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({path.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
