"""The Zenoh options every service shares, in one place.

Multicast scouting is always off (it fails in container networks); peers and
clients find each other through explicit endpoints. Shared memory is off by
default because containers do not share /dev/shm.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

MODES = ("peer", "client", "router")
DEFAULT_PORT = 7447


@dataclass(frozen=True)
class ZenohOptions:
    """How a service joins the Zenoh network."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    shared_memory: bool = False
    lease_ms: int = 2000
    """A hung peer is declared gone after this long (liveliness)."""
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
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise ValueError(f"zenoh endpoint {ep!r}: expected PROTOCOL/ADDRESS:PORT, e.g. tcp/127.0.0.1:7447")


def build_config(opts: ZenohOptions):
    """A ``zenoh.Config`` for ``opts`` (imports zenoh: shells only)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(opts.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(opts.shared_memory))
    conf.insert_json5("transport/link/tx/lease", str(int(opts.lease_ms)))
    if opts.mode == "client":
        # wait for a router that is not up yet instead of failing at once
        conf.insert_json5("connect/timeout_ms", "-1")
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
