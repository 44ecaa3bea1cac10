"""Who may connect to the viewer's server, and where it listens.

The server answers only requests whose ``Host`` header is the address it serves on
(:func:`allowed_host_names`; a page of another site that rebinds its own name to this machine's
address, "DNS rebinding", is refused with 421), and accepts a WebSocket only from its own page's
``Origin`` (a page of another site open in the same browser is refused with 403 and cannot read
the scene): :func:`request_refusal`. viser 1.1.1 has no hook for this, so
:func:`viser_serve_guarded` wraps the one ``websockets`` call viser makes to start serving,
only while a :class:`~mvdepth.export.viewer.Viewer` starts it.
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import logging
import socket
import threading
from collections.abc import Callable, Iterator
from http import HTTPStatus
from typing import Any
from urllib.parse import urlsplit

from mvdepth.errors import UserError
from mvdepth.utils.cli import one_line


class ViewerInputError(UserError, ValueError):
    """What the viewer was given cannot be shown or served (a prediction folder's files, a
    scene, ``--host``/``--port``); the message names the file or argument."""


LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
"""The names a loopback viewer also answers to (a browser on this machine may use any)."""

SEARCHED_PORTS = 100
"""How many ports from the requested one :class:`Viewer` tries before giving up."""

_log = logging.getLogger(__name__)


def canonical_host(name: str) -> str:
    """A host name lower-cased, or an IP address in its one spelling (no brackets, no zone, an
    IPv4-mapped IPv6 address as IPv4), so that equal addresses compare equal."""
    name = name.strip().lower()
    if name.startswith("[") and name.endswith("]"):
        name = name[1:-1]
    try:
        address = ipaddress.ip_address(name.split("%", 1)[0])
    except ValueError:
        return name
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return str(address)


def is_wildcard(host: str) -> bool:
    return canonical_host(host) in {"", "0.0.0.0", "::"}


def _is_loopback(host: str) -> bool:
    name = canonical_host(host)
    with contextlib.suppress(ValueError):
        return ipaddress.ip_address(name).is_loopback
    return name == "localhost"


def allowed_host_names(host: str) -> frozenset[str]:
    """The names (:func:`canonical_host`) a request's ``Host`` and ``Origin`` may carry for a server
    bound to ``host``; the address a request actually reached is accepted besides these.

    - loopback (``127.0.0.1``, ``::1``, ``localhost``): :data:`LOOPBACK_NAMES` and ``host``;
    - one address or name: that one only;
    - all interfaces (``0.0.0.0``, ``::``): :data:`LOOPBACK_NAMES`, this machine's host name and
      fully qualified name. Its IP addresses pass as "the address the request reached". This
      is safe without a token: DNS rebinding needs a name the attacker controls, and neither an
      IP address nor this machine's own name is one; a page of another site is refused by the
      ``Origin`` check. Machines on the network can look, which is what ``0.0.0.0`` asks for.
    """
    if is_wildcard(host):
        names = set(LOOPBACK_NAMES) | {
            canonical_host(socket.gethostname()),
            canonical_host(socket.getfqdn()),
        }
    elif _is_loopback(host):
        names = set(LOOPBACK_NAMES) | {canonical_host(host)}
    else:
        names = {canonical_host(host)}
    return frozenset(name for name in names if name)


def _netloc(text: str) -> tuple[str, int] | None:
    """``(name, port)`` of a ``Host`` value ``name[:port]`` (port 80 if absent), else ``None``."""
    if not text or any(c in text for c in "@/?#\\ \t"):
        return None
    try:
        parts = urlsplit(f"//{text}")
        port = parts.port
    except ValueError:  # a port that is not a number in 0-65535, or a broken [IPv6] literal
        return None
    if not parts.hostname:
        return None
    return canonical_host(parts.hostname), 80 if port is None else port


def _origin(text: str) -> tuple[str, int] | None:
    """``(name, port)`` of an ``Origin`` value ``http://name[:port]``, else ``None`` (``null``,
    another scheme: the viewer's page is only ever served over plain http)."""
    parts = urlsplit(text)
    if parts.scheme != "http" or parts.path or parts.query or parts.fragment:
        return None
    return _netloc(parts.netloc)


def request_refusal(
    headers: Any, local_address: tuple, names: frozenset[str]
) -> tuple[HTTPStatus, str] | None:
    """Why the viewer's server refuses a request, as ``(status, reason)``, or ``None`` to
    answer it. ``headers`` are its HTTP headers (websockets' ``Headers``), ``local_address`` the
    ``(ip, port, ...)`` it reached on this machine, ``names`` :func:`allowed_host_names`.

    Guaranteed refused: no ``Host`` or several, or one whose name is neither in ``names`` nor
    the reached address, or whose port is not the reached port (421 Misdirected Request: DNS
    rebinding); an ``Origin``, on any request, that is not ``http://`` + such a name and port
    (403 Forbidden: a page of another site); a WebSocket upgrade without an ``Origin`` (403:
    browsers always send one, so it is not the viewer's page).
    """
    reached = canonical_host(str(local_address[0])), int(local_address[1])

    def ours(where: tuple[str, int] | None) -> bool:
        return where is not None and where[1] == reached[1] and where[0] in names | {reached[0]}

    hosts = headers.get_all("Host")
    if len(hosts) != 1 or not ours(_netloc(hosts[0])):
        shown = hosts[0] if len(hosts) == 1 else f"{len(hosts)} Host headers"
        return HTTPStatus.MISDIRECTED_REQUEST, f"Host {shown!r} is not this viewer's address"
    origins = headers.get_all("Origin")
    upgrade = any("websocket" in value.lower() for value in headers.get_all("Upgrade"))
    if not origins:
        if upgrade:
            return HTTPStatus.FORBIDDEN, "a WebSocket without an Origin is not the viewer's page"
        return None
    if len(origins) != 1 or not ours(_origin(origins[0])):
        return HTTPStatus.FORBIDDEN, f"Origin {', '.join(origins)!r} is not this viewer's page"
    return None


class RequestGuard:
    """A websockets ``process_request``: answers the requests :func:`request_refusal` refuses
    with its status (and says so once per reason on the ``mvdepth.export.viewer`` logger, so a
    user whose browser is refused learns why), and lets the others through (``None``)."""

    def __init__(self, names: frozenset[str]):
        self.names = names
        self._told: set[str] = set()

    def __call__(self, connection: Any, request: Any) -> Any:
        refusal = request_refusal(request.headers, connection.local_address, self.names)
        if refusal is None:
            return None
        status, reason = refusal
        if reason not in self._told and len(self._told) < 20:  # bounded: a page may spam
            self._told.add(reason)
            _log.warning("mvdepth-view refused a request: %s (open the URL it printed)", reason)
        return connection.respond(status, f"{reason}\n")


SECURITY_HEADERS = {
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": "frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
}
"""Added to every answer: another site may not frame the viewer (clickjacking its controls)."""


def _add_security_headers(connection: Any, request: Any, response: Any) -> None:
    for name, value in SECURITY_HEADERS.items():
        response.headers[name] = value


_SERVE_LOCK = threading.Lock()


@contextlib.contextmanager
def viser_serve_guarded(guard: Callable[[Any, Any], Any]) -> Iterator[list]:
    """While open, a websockets server that viser starts runs ``guard`` on every request (the
    page's and the WebSocket upgrade's) before viser's own handler, and adds
    :data:`SECURITY_HEADERS` to its answers. Yields the list of those servers (websockets
    ``serve`` objects), for the caller to check that the one viser bound is among them.

    Why this way: viser 1.1.1 has no hook for its HTTP handling. ``ViserServer()`` starts, in
    its constructor, ``websockets.asyncio.server.serve(<its handler>, host, port,
    process_request=<its file server>)`` (``viser/infra/_infra.py``,
    ``WebsockServer._background_worker``). This replaces that one public websockets function
    for the constructor's duration only (a lock keeps viewers from overlapping), wraps its
    ``process_request`` (websockets' public hook) for viser's handler only and passes every
    other call through untouched. :class:`Viewer` refuses to run if the server viser bound was
    not wrapped (a viser that starts its server another way); the tests pin both.
    """
    import websockets.asyncio.server as websockets_server

    real_serve = websockets_server.serve
    started: list = []

    def serve(handler: Any, *args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        if getattr(handler, "__module__", None) != "viser.infra._infra":
            return real_serve(handler, *args, process_request=process_request, **kwargs)

        def checked(connection: Any, request: Any) -> Any:
            refusal = guard(connection, request)
            if refusal is not None or process_request is None:
                return refusal
            return process_request(connection, request)

        kwargs.setdefault("process_response", _add_security_headers)
        serving = real_serve(handler, *args, process_request=checked, **kwargs)
        started.append(serving)
        return serving

    with _SERVE_LOCK:
        websockets_server.serve = serve
        try:
            yield started
        finally:
            websockets_server.serve = real_serve


def listening_ports(started: list) -> set[int]:
    """The ports the websockets servers in ``started`` listen on."""
    ports = set()
    for serving in started:
        try:
            sockets = serving.server.sockets  # websockets' Server, then its asyncio.Server
        except AttributeError:  # an attempt that never bound (viser went on to the next port)
            continue
        ports.update(sock.getsockname()[1] for sock in sockets)
    return ports


def _try_listen(host: str, port: int) -> None:
    """Bind (and release) ``port`` on every address of ``host`` as asyncio's ``create_server``
    does (``SO_REUSEADDR``; IPv6 sockets IPv6-only); raises ``OSError`` if one cannot be."""
    infos = socket.getaddrinfo(
        host or None, port, socket.AF_UNSPEC, socket.SOCK_STREAM, 0, socket.AI_PASSIVE
    )
    for family, kind, proto, _, address in {info for info in infos}:
        with socket.socket(family, kind, proto) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            sock.bind(address)


def free_port(host: str, port: int, tries: int = SEARCHED_PORTS) -> int:
    """The first of ``port`` .. ``port + tries - 1`` (at most 65535) that ``host`` can listen on
    (``0``: any free port, chosen by the system when the server binds).

    Done here, not left to viser: viser's own search ends in a hang, not an error, when no
    port works (its ``start()`` waits forever on a thread that died or gave up). Raises
    :class:`ViewerInputError` naming ``--host``/``--port`` for a port outside 0-65535, a host
    this machine cannot listen on (not its address, not resolvable; a privileged port), or
    when every port searched is in use. Another program may still take the port before the
    viewer binds it; viser then takes the next one and :attr:`Viewer.url` says which.
    """
    if not 0 <= port <= 65535:
        raise ViewerInputError(f"--port {port}: not a port number (1-65535)")
    last = port if port == 0 else min(port + max(tries, 1) - 1, 65535)
    for candidate in range(port, last + 1):
        try:
            _try_listen(host, candidate)
        except socket.gaierror as error:
            raise ViewerInputError(f"--host {host!r}: no such address ({error.strerror})") from None
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                continue
            raise ViewerInputError(
                f"--host {host!r} --port {candidate}: cannot listen there ({one_line(error)})"
            ) from None
        return candidate
    if last == port:
        raise ViewerInputError(f"--port {port}: in use on {host}")
    raise ViewerInputError(f"--port {port}: ports {port}-{last} are all in use on {host}")


def no_share_url(verbose: bool = True) -> None:
    """Stands in for viser's ``request_share_url``: the viewer never opens a public tunnel."""
    return None
