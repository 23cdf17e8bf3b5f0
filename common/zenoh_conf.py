"""The Zenoh options every service shares, in one place.

Multicast scouting is always off (it fails in container networks); peers and
clients find each other through explicit endpoints. Shared memory is off by
default because containers do not share /dev/shm. Endpoints are checked here
(`check_endpoint`), and a client gives up on its router after a timeout.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field

MODES = ("peer", "client", "router")
CONNECT_TIMEOUT_S = 10.0
"""A client gives up on its router after this long (a peer's links come up in the background)."""
CONNECT_RETRY = {"period_init_ms": 20, "period_max_ms": 100, "period_increase_factor": 2}
"""How often an endpoint that does not answer yet is tried again: after 20 ms, then twice as long
each time up to every 100 ms. Zenoh's own first retry comes after a full second, and the
processes of a bench start together, so most of a lockstep run's start-up was that second; a cap
of a second still let a service that came up ~1 s after its peer started connecting wait 0.3 s more."""
PEER_OPEN_WAIT_MS = 0
"""How long opening a peer session waits for its links (Zenoh's ``scouting/delay``): not at all.
Zenoh waits 500 ms by default when an endpoint it connects to is not up yet, and the processes
of a bench start together; the links come up in the background and each service waits for the
liveliness of the ones it needs."""
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
PATH_PROTOCOLS = ("unixsock-stream",)


def check_endpoint(endpoint: str, listen: bool = False) -> str:
    """``endpoint`` if it is a Zenoh endpoint this bench can use, else ValueError saying why.

    ``PROTOCOL/HOST:PORT`` (tcp, udp, tls, quic, ws; an IPv6 host in brackets) or
    ``unixsock-stream/PATH``, optionally followed by Zenoh's ``?metadata`` and
    ``#config``. Port 0 (any free port) only to listen on. Zenoh itself takes
    ``tcp/127.0.0.1:99999`` and retries it for ever, so the form is checked here;
    whether the host answers is found out by connecting.
    """
    example = "e.g. tcp/127.0.0.1:7447"
    protocol, slash, rest = endpoint.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not slash or not address:
        raise ValueError(f"zenoh endpoint {endpoint!r}: expected PROTOCOL/ADDRESS:PORT, {example}")
    if protocol in PATH_PROTOCOLS:
        return endpoint
    if protocol not in IP_PROTOCOLS:
        raise ValueError(f"zenoh endpoint {endpoint!r}: unknown protocol {protocol!r}; use one of "
                         f"{', '.join(IP_PROTOCOLS + PATH_PROTOCOLS)}")
    host, colon, port = address.rpartition(":")
    if not colon or host in ("", "[]") or (host.startswith("[") != host.endswith("]")):
        raise ValueError(f"zenoh endpoint {endpoint!r}: expected {protocol}/HOST:PORT, {example}")
    if not port.isdigit() or not (0 if listen else 1) <= int(port) <= 65535:
        raise ValueError(f"zenoh endpoint {endpoint!r}: the port must be a number in "
                         f"[{0 if listen else 1}, 65535], {example}")
    return endpoint


@dataclass(frozen=True)
class ZenohOptions:
    """How a service joins the Zenoh network."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    shared_memory: bool = False
    lease_ms: int = 2000
    """A hung peer is declared gone after this long (liveliness)."""
    connect_timeout_s: float = CONNECT_TIMEOUT_S
    """Client mode: ``open()`` fails (``connect/timeout_ms``) if the router does not answer in this long."""
    user: str | None = None
    password: str | None = None
    """Credentials this session authenticates with (the router's dictionary)."""
    users_file: str | None = None
    """Router only: the user/password dictionary to check sessions against."""
    access_control: dict | None = None
    """Router only: the access-control policy (``common.security.access_policy``)."""
    extra: dict[str, str] = field(default_factory=dict)
    """Further JSON5 settings by path."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode {self.mode!r}: use one of {', '.join(MODES)}")
        for ep in self.connect:
            check_endpoint(ep)
        for ep in self.listen:
            check_endpoint(ep, listen=True)
        if not self.connect_timeout_s > 0:
            raise ValueError(f"connect timeout {self.connect_timeout_s} s: must be > 0")


def build_config(opts: ZenohOptions):
    """A ``zenoh.Config`` for ``opts`` (imports zenoh: shells only)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(opts.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    if opts.mode == "peer":
        conf.insert_json5("scouting/delay", str(PEER_OPEN_WAIT_MS))
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(opts.shared_memory))
    conf.insert_json5("transport/link/tx/lease", str(int(opts.lease_ms)))
    if opts.mode == "client":
        # wait a while for a router that is not up yet, then fail rather than wait for ever
        conf.insert_json5("connect/timeout_ms", str(int(opts.connect_timeout_s * 1000)))
        conf.insert_json5("connect/exit_on_failure", "true")
    if opts.user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(opts.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(opts.password or ""))
    if opts.users_file is not None:
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(opts.users_file))
    if opts.access_control is not None:
        conf.insert_json5("access_control", json.dumps(opts.access_control))
    for path, value in opts.extra.items():
        conf.insert_json5(path, value)
    return conf


def loopback_endpoint(port: int) -> str:
    """``tcp/127.0.0.1:PORT``."""
    return f"tcp/127.0.0.1:{port}"
