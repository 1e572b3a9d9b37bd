"""The live view without a browser: it starts on a free loopback port, serves the page, holds the
expected scene and stops cleanly."""

import socket
import urllib.error
import urllib.request

import pytest

viser = pytest.importorskip("viser", reason="the view extra is not installed (pip install -e '.[view]')")

from sufleca.errors import InputError
from sufleca.view.server import check_address, start


def get(url: str) -> tuple[int, bytes]:
    with urllib.request.urlopen(url, timeout=10) as resp:
        return resp.status, resp.read()


@pytest.fixture(scope="module")
def demo_view(demo_dir):
    handle = start(demo_dir, host="127.0.0.1", port=0, verbose=False)
    yield handle
    handle.stop()


def test_the_page_is_served_on_loopback(demo_view):
    assert demo_view.url.startswith("http://127.0.0.1:") and demo_view.port > 0
    status, body = get(demo_view.url)
    assert status == 200 and b"<html" in body.lower() and len(body) > 10_000  # viser's client, from the wheel


def test_the_scene_holds_every_aligned_cad_with_a_toggle(demo_view, demo_dir):
    import json

    data = json.loads((demo_dir / "result.json").read_text())
    ok = [i for i, row in enumerate(data["objects"]) if row["result"]["status"] == "ok"]
    assert demo_view.kind == "alignment"
    assert demo_view.instance_names() == sorted(f"/cads/{i}" for i in ok)
    assert set(demo_view.toggles) == set(demo_view.cads)
    name = demo_view.instance_names()[0]
    demo_view.set_cad_visible(name, False)
    assert demo_view.cads[name].visible is False and demo_view.toggles[name].value is False
    demo_view.set_cad_visible(name, True)
    assert demo_view.cads[name].visible is True and demo_view.toggles[name].value is True
    with pytest.raises(InputError, match="no CAD '/cads/99'"):
        demo_view.set_cad_visible("/cads/99", False)


def test_a_dataset_run_is_served_and_stops_cleanly(run_dir):
    handle = start(run_dir / "pred.csv", port=0, verbose=False)
    url, port = handle.url, handle.port
    try:
        assert handle.kind == "dataset" and handle.instance_names() == []  # no --data: poses only
        assert get(url)[0] == 200
    finally:
        handle.stop()
    with pytest.raises((urllib.error.URLError, ConnectionError)):
        get(url)
    with socket.socket() as s:  # nothing listens there any more (closed connections may linger in TIME_WAIT)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))


def test_a_folder_it_cannot_show_starts_no_server(tmp_path):
    with pytest.raises(InputError, match="holds neither"):
        start(tmp_path, port=0, verbose=False)


@pytest.mark.parametrize("host, port, message", [("127.0.0.1", 70000, "--port: 70000"),
                                                 ("no-such-host.invalid", 0, "--host: unknown address"),
                                                 ("192.0.2.1", 0, "--host: cannot listen on 192.0.2.1")])
def test_bad_addresses_are_one_line(host, port, message):
    with pytest.raises(InputError, match=message):
        check_address(host, port)
