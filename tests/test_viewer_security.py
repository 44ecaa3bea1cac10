"""mvdepth-view answers only its own page: a WebSocket from another site's page (Origin) or a
request naming another host (DNS rebinding) is refused, on a real server on 127.0.0.1.

Every connection here goes to 127.0.0.1; a "foreign host" is only a ``Host`` header."""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import socket

import numpy as np
import pytest
import viser
import websockets.asyncio.server
from websockets.datastructures import Headers
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from mvdepth.export import viewer as viewer_module
from mvdepth.export.viewer import Scene, Viewer
from mvdepth.export.viewer_access import (
    ViewerInputError,
    allowed_host_names,
    free_port,
    request_refusal,
)

PROTOCOL = f"viser-v{viser.__version__}"  # viser refuses a client of another version


def tiny_scene() -> Scene:
    image = np.full((12, 16, 3), 180, np.uint8)
    intrinsics = np.array([[[16.0, 0, 8], [0, 16, 6], [0, 0, 1]]])
    return Scene("x", ["a"], [image], [np.ones((12, 16), np.float32)], np.eye(4)[None], intrinsics)


@pytest.fixture(scope="module")
def served():
    """``(viewer, port)``: a viewer of a tiny scene on 127.0.0.1, any free port."""
    viewer = Viewer([tiny_scene()], host="127.0.0.1", port=0)
    try:
        yield viewer, viewer.server.get_port()
    finally:
        viewer.close()


def get(port: int, host_header: str) -> tuple[int, http.client.HTTPResponse, bytes]:
    """GET / from 127.0.0.1:``port`` with ``Host: host_header``."""
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        connection.request("GET", "/", headers={"Host": host_header})
        response = connection.getresponse()
        return response.status, response, response.read()
    finally:
        connection.close()


def websocket(port: int, origin: str | None, host_header: str | None = None):
    """A WebSocket to 127.0.0.1:``port`` with ``origin``; ``host_header`` (the name a rebinding
    page's browser would send) in place of ``127.0.0.1:port``."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    uri = f"ws://{host_header or f'127.0.0.1:{port}'}/"
    try:
        return connect(
            uri, sock=sock, origin=origin, subprotocols=[PROTOCOL], open_timeout=10, proxy=None
        )
    except BaseException:
        sock.close()
        raise


def refused_status(port: int, origin: str | None, host_header: str | None = None) -> int:
    with pytest.raises(InvalidStatus) as refusal:
        websocket(port, origin, host_header).close()
    return refusal.value.response.status_code


def test_a_websocket_from_another_sites_page_is_refused(served):
    """A page of evil.example open in the same browser cannot read the scene: its WebSocket
    (Origin http://evil.example) is refused with 403, so is one without an Origin or with
    "null" (a sandboxed frame, a file:// page) or the right host on another port."""
    _, port = served
    for origin in ["http://evil.example", f"http://evil.example:{port}", "null", None,
                   f"http://127.0.0.1:{port + 1}", f"https://127.0.0.1:{port}"]:  # fmt: skip
        assert refused_status(port, origin) == 403, origin


def test_a_websocket_naming_another_host_is_refused(served):
    """DNS rebinding: evil.example's page, its name now resolving to 127.0.0.1, opens a
    WebSocket to "its own" host: Host and Origin are both evil.example, refused with 421."""
    _, port = served
    for name in [f"evil.example:{port}", f"127.0.0.1.evil.example:{port}", f"localhost.:{port}"]:
        assert refused_status(port, f"http://{name}", host_header=name) == 421, name
    # The viewer's own Origin does not make a foreign Host acceptable.
    assert refused_status(port, f"http://127.0.0.1:{port}", f"evil.example:{port}") == 421


def test_a_page_request_naming_another_host_is_refused(served):
    """GET / with ``Host: evil.example:PORT`` (or this host on another port, or no usable
    Host) is refused with 421 before viser serves the page."""
    _, port = served
    for host in [f"evil.example:{port}", "evil.example", f"127.0.0.1:{port + 1}", "127.0.0.1",
                 f"user@127.0.0.1:{port}", f"127.0.0.1:{port}/x", ""]:  # fmt: skip
        status, _, body = get(port, host)
        assert status == 421, host
        assert b"<html" not in body.lower(), host


def test_the_viewers_own_page_and_websocket_are_accepted(served):
    """The viewer's own origin, by the address it printed or by a loopback name, gets the
    page (with headers that forbid framing by other sites) and a WebSocket that receives the
    scene's messages."""
    viewer, port = served
    assert viewer.url == f"http://127.0.0.1:{port}"
    for host in [f"127.0.0.1:{port}", f"localhost:{port}", f"LOCALHOST:{port}", f"[::1]:{port}"]:
        status, response, body = get(port, host)
        assert status == 200 and b"<html" in body.lower(), host
        assert response.getheader("X-Frame-Options") == "DENY"
        assert "frame-ancestors 'none'" in response.getheader("Content-Security-Policy")
    for name in [f"127.0.0.1:{port}", f"localhost:{port}"]:
        with websocket(port, f"http://{name}", host_header=name) as ws:
            message = ws.recv(timeout=10)
        assert isinstance(message, bytes) and len(message) > 100, name


def test_the_rules_for_each_kind_of_bind_address(monkeypatch):
    """request_refusal on its own: which Host/Origin pass for a loopback, a specific and an
    all-interfaces (0.0.0.0) bind; the address a request reached always passes."""
    monkeypatch.setattr(socket, "gethostname", lambda: "Box")  # no name lookups from a test
    monkeypatch.setattr(socket, "getfqdn", lambda: "box.lab.example")

    def refusal(names, host, origin=None, reached=("127.0.0.1", 8080), upgrade=True):
        headers = Headers()
        if host is not None:
            headers["Host"] = host
        if origin is not None:
            headers["Origin"] = origin
        if upgrade:
            headers["Upgrade"] = "websocket"
        found = request_refusal(headers, reached, names)
        return None if found is None else int(found[0])

    loopback = allowed_host_names("127.0.0.1")
    assert loopback >= {"localhost", "127.0.0.1", "::1"}
    assert refusal(loopback, "localhost:8080", "http://127.0.0.1:8080") is None
    assert refusal(loopback, "127.0.0.1:8080", None, upgrade=False) is None  # a page load
    assert refusal(loopback, "127.0.0.1:8080", "http://evil.example", upgrade=False) == 403
    assert refusal(loopback, None) == 421
    lan = ("192.168.1.20", 8080)
    specific = allowed_host_names("192.168.1.20")
    assert specific == {"192.168.1.20"}
    assert refusal(specific, "192.168.1.20:8080", "http://192.168.1.20:8080", lan) is None
    assert refusal(specific, "localhost:8080", "http://localhost:8080", lan) == 421
    everywhere = allowed_host_names("0.0.0.0")
    assert {"localhost", "box", "box.lab.example"} <= everywhere
    name = "box.lab.example"
    # This machine's address (the one reached) and its name pass; a rebinding name does not.
    assert refusal(everywhere, "192.168.1.20:8080", "http://192.168.1.20:8080", lan) is None
    assert refusal(everywhere, f"{name}:8080", f"http://{name}:8080", lan) is None
    assert refusal(everywhere, "10.9.9.9:8080", "http://10.9.9.9:8080", lan) == 421
    assert refusal(everywhere, "evil.example:8080", "http://evil.example:8080", lan) == 421
    two_hosts = Headers([("Host", "127.0.0.1:8080"), ("Host", "evil.example:8080")])
    assert request_refusal(two_hosts, ("127.0.0.1", 8080), loopback)[0] == 421


def test_the_guard_is_installed_only_around_viser_and_fails_closed(monkeypatch):
    """The assumption about viser 1.1.1 is pinned: it starts its server through
    websockets.asyncio.server.serve, which the viewer wraps only while constructing it (then
    the original is back) and only for viser's handler (another server passes through); a
    viser that starts its server otherwise makes Viewer refuse to run."""
    original = websockets.asyncio.server.serve
    with Viewer([tiny_scene()], port=0) as viewer:
        assert websockets.asyncio.server.serve is original
        port = viewer.server.get_port()
        assert get(port, f"evil.example:{port}")[0] == 421

    async def serve_another() -> object:  # a websockets server that is not viser's
        async with websockets.asyncio.server.serve(lambda _: None, "127.0.0.1", 0) as server:
            return server.process_request

    with viewer_module.viser_serve_guarded(lambda *_: None) as started:
        assert asyncio.run(serve_another()) is None and started == []  # passed through
    monkeypatch.setattr(
        viewer_module, "viser_serve_guarded", lambda guard: contextlib.nullcontext([])
    )
    with pytest.raises(RuntimeError, match="cannot check who connects"):
        Viewer([tiny_scene()], port=0)


def test_the_share_button_never_opens_a_public_tunnel(served, monkeypatch):
    """viser's share button would tunnel the scene to share.viser.studio: the viewer's server
    answers a share request without opening any tunnel."""
    import viser._viser

    def no_tunnel(*args, **kwargs):
        raise AssertionError("a share tunnel was opened")

    monkeypatch.setattr(viser._viser, "ViserTunnel", no_tunnel)
    viewer, _ = served
    assert viewer.server.request_share_url() is None


def test_ports_and_hosts_it_cannot_serve_on_are_named():
    """free_port: a port in use moves to the next; none free, a port out of range or an
    address that is not this machine's ends in an error naming --port/--host, not a hang."""
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        assert free_port("127.0.0.1", taken) != taken
        with pytest.raises(ViewerInputError, match=f"--port {taken}: .*in use"):
            free_port("127.0.0.1", taken, tries=1)
    with pytest.raises(ViewerInputError, match="--port 99999"):
        free_port("127.0.0.1", 99999)
    with pytest.raises(ViewerInputError, match="--host '192.0.2.1'"):  # TEST-NET-1: no machine's
        free_port("192.0.2.1", 8080)
