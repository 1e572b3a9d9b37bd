"""The view in a real browser: headless Chromium (SwiftShader WebGL) loads it from loopback, draws
the 3D scene, hides a CAD when its checkbox is clicked, and asks for nothing off the machine.

Skipped only where there is no Chromium with chromedriver or no selenium (``scripts/setup.sh dev``
installs them); under CI (``CI`` set) a missing browser is a failure, not a skip.
"""

import os
import time

import numpy as np
import pytest

pytest.importorskip("viser", reason="the view extra is not installed (pip install -e '.[view]')")

from sufleca.view.browser import Browser, find_chromium, image_variance, mean_abs_diff
from sufleca.view.data import read_alignment
from sufleca.view.export import export
from sufleca.view.server import start

pytestmark = pytest.mark.slow

MISSING = "no Chromium with chromedriver, or no selenium: apt-get install chromium chromium-driver; pip install selenium"
ALLOWED = ("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:", "about:", "chrome:", "chrome-extension:",
           "file:", "devtools:")
BLANK_VARIANCE = 100.0  # grey-level variance of a drawn scene is in the thousands; a blank canvas is ~0


def _browser_or_skip():
    try:
        import selenium
    except ImportError:
        selenium = None
    if selenium is None or find_chromium() is None:
        if os.environ.get("CI"):
            pytest.fail(f"CI must have a browser (scripts/setup.sh dev installs it): {MISSING}")
        pytest.skip(MISSING)


@pytest.fixture(scope="module")
def live(demo_dir):
    _browser_or_skip()
    handle = start(demo_dir, host="127.0.0.1", port=0, verbose=False)
    try:
        with Browser(1280, 800) as browser:
            browser.open(handle.url)
            yield handle, browser
    finally:
        handle.stop()


def pink_pixels(image: np.ndarray) -> int:
    """Pixels of the first CAD's colour (the palette's (230, 25, 75), shaded by the lights)."""
    r, g, b = (image[..., k].astype(int) for k in range(3))
    return int(np.sum((r > 120) & (r - g > 90) & (r - b > 40)))


def wait_for(predicate, timeout: float = 15.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.25)
    return False


def test_the_scene_is_drawn_and_a_click_hides_a_cad(live):
    handle, browser = live
    first = browser.wait_for_scene(timeout=90)
    assert image_variance(first) > BLANK_VARIANCE
    name = "/cads/0"
    # one hide-and-show round first: what the page loads late (the frustum's image) and the first
    # click's own changes are then in every shot compared below
    browser.click_checkbox("show CAD 0:bathtub")
    assert wait_for(lambda: handle.toggles[name].value is False)
    browser.click_checkbox("show CAD 0:bathtub")
    assert wait_for(lambda: handle.toggles[name].value is True)
    shown = browser.settled(browser.wait_for_change(browser.canvas(), timeout=5), time.monotonic() + 20)
    assert image_variance(shown) > BLANK_VARIANCE
    assert pink_pixels(shown) > 500  # the bathtub, CAD 0, is in view

    browser.click_checkbox("show CAD 0:bathtub")
    assert wait_for(lambda: handle.toggles[name].value is False), "the click did not reach the server"
    # viser sets the checkbox's value before it runs the callback that hides the node: wait for both
    assert wait_for(lambda: handle.cads[name].visible is False), "the CAD node was not hidden"
    hidden = browser.wait_for_change(shown)
    diff = mean_abs_diff(shown, hidden)
    assert diff > 0.3, f"hiding the CAD changed the canvas by {diff:.2f} grey levels only"
    assert pink_pixels(hidden) < 0.5 * pink_pixels(shown)

    browser.click_checkbox("show CAD 0:bathtub")
    assert wait_for(lambda: handle.toggles[name].value is True)
    # the CAD comes back (its pink pixels, within 20 s) and the canvas changes back from the hidden
    # shot; not "equal to the first shot pixel for pixel": what the page redraws besides (a late
    # texture, a layout shift of a pixel) moves that comparison as much as the CAD itself
    again = browser.wait_for_change(hidden)
    end = time.monotonic() + 20
    while pink_pixels(again) <= 0.8 * pink_pixels(shown) and time.monotonic() < end:
        time.sleep(0.5)
        again = browser.canvas()
    assert mean_abs_diff(again, hidden) > 0.5 * diff, "showing the CAD again did not change the canvas"
    assert pink_pixels(again) > 0.8 * pink_pixels(shown)


def test_the_page_asks_for_nothing_off_the_machine(live):
    _, browser = live
    browser.wait_for_scene(timeout=90)
    urls = browser.requested_urls()
    assert any(u.startswith("http://127.0.0.1") for u in urls)
    assert [u for u in urls if not u.startswith(ALLOWED)] == []


def test_the_static_export_draws_from_disk(demo_dir, tmp_path):
    _browser_or_skip()
    export(read_alignment(demo_dir), tmp_path / "page")
    with Browser(1000, 700) as browser:
        browser.open((tmp_path / "page" / "scene.html").as_uri())
        shot = browser.wait_for_scene(timeout=90)
        assert image_variance(shot) > BLANK_VARIANCE
        assert [u for u in browser.requested_urls() if not u.startswith(ALLOWED)] == []


def test_the_docs_screenshot_can_be_regenerated(demo_dir, tmp_path):
    """What makes docs/images/view.png: a PNG of the window, the scene drawn, under 300 KB."""
    _browser_or_skip()
    from PIL import Image

    from sufleca.view.screenshot import take_screenshot

    path = take_screenshot(demo_dir, tmp_path / "view.png", width=1000, height=700)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size < 300_000
    with Image.open(path) as im:
        assert im.size[0] == 1000 and image_variance(np.asarray(im.convert("RGB"))) > BLANK_VARIANCE


def green_pixels(image: np.ndarray) -> int:
    """Pixels of a fused object's colour (objects.FUSION_COLORS["fused"], (60, 180, 75), shaded)."""
    r, g, b = (image[..., k].astype(int) for k in range(3))
    return int(np.sum((g > 90) & (g - r > 50) & (g - b > 35)))


def poll_canvas(browser, predicate, timeout: float):
    """The first canvas shot for which ``predicate(shot)`` holds, polled for up to ``timeout`` s, else the last."""
    end = time.monotonic() + timeout
    shot = browser.canvas()
    while not predicate(shot) and time.monotonic() < end:
        time.sleep(0.5)
        shot = browser.canvas()
    return shot


def test_fused_objects_are_drawn_in_the_world_and_a_click_hides_one(objects_csv):
    """`sufleca view objects.csv --data ROOT`: the fused bathtub (the scene's only green object)
    is drawn, its checkbox hides it and brings it back."""
    _browser_or_skip()
    path, root, _ = objects_csv
    handle = start(path, host="127.0.0.1", port=0, data_root=root, verbose=False)
    try:
        with Browser(1280, 800) as browser:
            browser.open(handle.url)
            assert image_variance(browser.wait_for_scene(timeout=180)) > BLANK_VARIANCE
            shown = poll_canvas(browser, lambda s: green_pixels(s) > 1500, timeout=60)
            n_shown = green_pixels(shown)
            assert n_shown > 1500, f"the fused bathtub's green covers {n_shown} pixels only"

            browser.click_checkbox("show 0:bathtub")
            assert wait_for(lambda: handle.toggles["/objects/0"].value is False), "the click did not reach the server"
            assert wait_for(lambda: handle.cads["/objects/0"].visible is False), "the object node was not hidden"
            hidden = poll_canvas(browser, lambda s: green_pixels(s) < 0.2 * n_shown, timeout=30)
            assert green_pixels(hidden) < 0.2 * n_shown, (green_pixels(hidden), n_shown)
            assert image_variance(hidden) > BLANK_VARIANCE  # the other objects and the cameras are still there

            browser.click_checkbox("show 0:bathtub")
            assert wait_for(lambda: handle.toggles["/objects/0"].value is True)
            again = poll_canvas(browser, lambda s: green_pixels(s) > 0.8 * n_shown, timeout=30)
            assert green_pixels(again) > 0.8 * n_shown, (green_pixels(again), n_shown)
            assert [u for u in browser.requested_urls() if not u.startswith(ALLOWED)] == []
    finally:
        handle.stop()
