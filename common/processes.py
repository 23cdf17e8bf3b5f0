"""Child processes that never outlive the process that started them."""

from __future__ import annotations

import os
import signal


def die_with_parent():
    """A ``preexec_fn``: the child gets SIGTERM when this process dies, so no service is orphaned.

    The services stop on SIGTERM at every stage, start-up included
    (``common.service_cli``: a client still waiting for its router used to miss it,
    blocked in ``zenoh.open``, and outlived a killed runner). A parent that died
    before the request was made is noticed too.
    """
    import ctypes

    parent = os.getpid()
    try:  # looked up here: between fork and exec the child only calls it (no dlopen, whose lock
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # another thread may have held at the fork)
    except (OSError, AttributeError):
        return None

    def in_child() -> None:
        prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # gone already: the request came too late to fire
            os._exit(1)

    return in_child
