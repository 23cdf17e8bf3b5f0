"""Child processes that never outlive the process that started them, work forked alongside, a
command's quick exit."""

from __future__ import annotations

import atexit
import json
import os
import pickle
import signal
import sys
import threading
from typing import NoReturn


def die_with_parent(parent: int | None = None):
    """A ``preexec_fn``: the child gets SIGTERM when this process (or ``parent``) dies, so no
    service is orphaned. A child forked by another process calls it with that parent's pid.

    The services stop on SIGTERM at every stage, start-up included
    (``common.service_cli``: a client still waiting for its router used to miss it,
    blocked in ``zenoh.open``, and outlived a killed runner). A parent that died
    before the request was made is noticed too.
    """
    import ctypes

    parent = os.getpid() if parent is None else parent
    try:  # looked up here: between fork and exec the child only calls it (no dlopen, whose lock
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # another thread may have held at the fork)
    except (OSError, AttributeError):
        return None

    def in_child() -> None:
        prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # gone already: the request came too late to fire
            os._exit(1)

    return in_child


def exit_now(code: object) -> NoReturn:
    """End the process with ``code`` as ``sys.exit(code)`` would, without the interpreter's teardown.

    After a run, freeing every module and object (numba's and the SDKs' included) took some
    0.3 s of a 5 s main job. What an exit must do is done here: the ``atexit`` handlers run,
    standard output and error are flushed, and the exit code is Python's (None is 0, an
    integer itself, anything else is printed and is 1). Where a non-daemon thread is still
    alive (the interpreter would wait for it), or when an ``atexit`` handler fails, the
    ordinary exit runs instead. Every file a command writes is closed by then.
    """
    if any(t is not threading.main_thread() and not t.daemon for t in threading.enumerate()):  # the living ones
        sys.exit(code)
    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:
        print(code, file=sys.stderr)
        status = 1
    try:
        atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:
                stream.flush()
    except Exception:  # noqa: BLE001 - the ordinary exit reports it as it always would
        sys.exit(code)
    os._exit(status & 0xFF)


class Forked:
    """A call running in a forked copy of this process (`fork_call`); `result` waits for its value."""

    def __init__(self, pid: int, fd: int) -> None:
        self.pid = pid
        self._fd = fd

    def result(self) -> object:
        """The call's value (JSON), once the child has exited; ChildProcessError if it failed or died."""
        with os.fdopen(self._fd, "rb") as stream:
            data = stream.read()  # to the end: the child has exited, or closed its end
        _, status = os.waitpid(self.pid, 0)
        code = os.waitstatus_to_exitcode(status)
        if code != 0 or not data:
            raise ChildProcessError(f"the forked process {self.pid} " + (
                f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"))
        return json.loads(data)


def fork_call(call) -> Forked | None:
    """Run ``call()`` (returning JSON-able data) in a forked copy of this process, alongside it.

    The child has this process's memory as it is (nothing is sent), ends on SIGINT and SIGTERM,
    prints its traceback if ``call`` raises and leaves by ``os._exit`` (none of this process's
    ``atexit`` work runs twice). None where forking is not safe or not possible (another Python
    thread is running, or Zenoh's runtime threads, loaded with it: a lock one of them holds would
    stay held in the child; no ``os.fork``; no process left): the caller then does the work itself.
    """
    forked = _safe_fork(1)
    if forked is None:
        return None
    pid, [(read_fd, write_fd)] = forked
    if pid == 0:
        os.close(read_fd)
        _child(call, write_fd)
    os.close(write_fd)
    return Forked(pid, read_fd)


def _safe_fork(pipes: int) -> tuple[int, list[tuple[int, int]]] | None:
    """``os.fork()`` where it is safe (see `fork_call`), with ``pipes`` new pipes (read, write) made
    first; None where it is not, or not possible."""
    if not hasattr(os, "fork") or threading.active_count() > 1 or "zenoh" in sys.modules:
        return None
    made: list[tuple[int, int]] = []
    try:
        for _ in range(pipes):
            made.append(os.pipe())
        return os.fork(), made
    except OSError:
        for fd in (fd for pair in made for fd in pair):
            os.close(fd)
        return None


def _child(work, result_fd: int) -> NoReturn:
    """A forked child's life: SIGINT and SIGTERM end it, ``work()``'s value (JSON) goes to ``result_fd``, a
    failure prints its traceback, and it leaves by ``os._exit`` (none of the parent's ``atexit`` work)."""
    status = 1
    try:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        data = json.dumps(work()).encode()
        with os.fdopen(result_fd, "wb") as stream:
            stream.write(data)
        status = 0
    except BaseException:  # noqa: BLE001 - whatever it is, it must not run on as the parent
        import traceback

        traceback.print_exc()
    finally:
        os._exit(status)


class Ready:
    """A forked copy of this process that has prepared itself (`fork_ready`) and waits for its one call."""

    def __init__(self, pid: int, to_child: int, from_child: int) -> None:
        self.pid = pid
        self._to_child = to_child
        self._forked = Forked(pid, from_child)

    def call(self, function, *args) -> Forked:
        """Run ``function(*args)`` there (both pickled: a module-level function, data made since the fork);
        its `Forked.result` is the call's value. A child that died meanwhile fails in `Forked.result`."""
        try:
            with os.fdopen(self._to_child, "wb") as stream:
                pickle.dump((function, args), stream, protocol=pickle.HIGHEST_PROTOCOL)
        except OSError:  # it is gone: result() says so
            pass
        return self._forked


def fork_ready(setup) -> Ready | None:
    """Fork now a copy of this process that runs ``setup()`` (imports, say) and then waits for the one
    call `Ready.call` sends it: for work that comes once this process can no longer fork (`fork_call`
    refuses once Zenoh's threads run), or to have the imports done by then.

    As `fork_call`: None where forking is not safe; SIGINT and SIGTERM end the child; a failure
    prints its traceback. The child also ends with this process (SIGTERM when it exits or dies,
    called or not).
    """
    on_parent_death = die_with_parent()
    forked = _safe_fork(2)
    if forked is None:
        return None
    pid, [(call_read, call_write), (result_read, result_write)] = forked
    if pid == 0:
        os.close(call_write)
        os.close(result_read)

        def work():
            if on_parent_death is not None:
                on_parent_death()
            setup()
            with os.fdopen(call_read, "rb") as stream:
                try:
                    function, args = pickle.load(stream)
                except EOFError:  # never called: the parent is done without it
                    os._exit(0)
            return function(*args)

        _child(work, result_write)
    os.close(call_read)
    os.close(result_write)
    return Ready(pid, call_write, result_read)
