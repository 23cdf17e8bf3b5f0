"""The Zenoh options every service shares, in one place (STYLE.md §5).

Multicast scouting is always off (it fails in container networks); peers and
clients find each other through explicit endpoints. Shared memory is off by
default because containers do not share /dev/shm (../shared/ZENOH_RERUN.md).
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
    extra: dict[str, str] = field(default_factory=dict)
    """Further JSON5 settings by path, e.g. access control (issue 5)."""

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
    for path, value in opts.extra.items():
        conf.insert_json5(path, value)
    return conf


def loopback_endpoint(port: int) -> str:
    """``tcp/127.0.0.1:PORT``."""
    return f"tcp/127.0.0.1:{port}"
