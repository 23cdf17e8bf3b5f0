"""Service processes forked from a warm fork server: a lockstep bench starts in milliseconds.

A service started as ``python -m services.…`` spends about a second of CPU before it can
work: the interpreter, its imports, and loading the compiled kernels from numba's cache
(mostly numba's own start). Three of them on a two-core machine took 1.0-1.4 s of every
lockstep run. Here one fork server per runner process (Python's ``multiprocessing``
``forkserver``, started on first use or by `start_fork_server`) imports the three services
and loads their kernels once (`valvebench.service_preload`); each service is then a fork of
it that runs the same ``main`` with the same arguments as on the command line. The fork
server never opens a Zenoh session or starts a thread, so nothing is forked mid-way.

`ServiceProcess` has what the bench uses of a ``subprocess.Popen`` (``args``, ``pid``,
``poll``, ``wait``, ``send_signal``, ``kill``), so `valvebench.zenoh_run.Bench` holds either.
A service gets SIGTERM when the fork server dies, and the fork server ends with the
process that started it, however it ends: nothing outlives a killed runner. Its process
title is its command line (``setproctitle``), so ``ps`` shows which service it is.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import subprocess
import sys

from common.processes import die_with_parent

PRELOAD = "valvebench.service_preload"

_context = None


def _fork_context():
    global _context
    if _context is None:
        _context = multiprocessing.get_context("forkserver")
        _context.set_forkserver_preload([PRELOAD])
    return _context


def start_fork_server() -> None:
    """Start the fork server now (it loads the services while the caller goes on); idempotent."""
    from multiprocessing import forkserver

    _fork_context()
    forkserver.ensure_running()


def _let_the_fork_server_go() -> None:
    """Close what ``multiprocessing`` hands every child to keep its fork server and resource
    tracker alive while the child lives: a service starts no process of its own, and holding
    them would keep the fork server, whose end ends the service, alive after a killed runner."""
    from multiprocessing import forkserver, resource_tracker

    for holder, name in ((forkserver._forkserver, "_forkserver_alive_fd"), (resource_tracker._resource_tracker, "_fd")):
        fd = getattr(holder, name, None)
        if isinstance(fd, int):
            try:
                os.close(fd)
            except OSError:
                pass
            setattr(holder, name, None)


def _serve(module: str, argv: list[str], env: dict[str, str], cwd: str, log_path: str | None) -> None:
    """In the forked child: become ``python -m module argv…`` with ``env``, output to ``log_path``."""
    import setproctitle

    end_with_the_fork_server = die_with_parent(os.getppid())
    if end_with_the_fork_server is not None:
        end_with_the_fork_server()
    _let_the_fork_server_go()
    out = os.open(log_path or os.devnull, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(out, 1)
    os.dup2(out, 2)
    os.close(out)
    sys.stdout.reconfigure(line_buffering=True)
    # the title first: setproctitle finds the room for it beside the environment as the process began
    setproctitle.setproctitle(" ".join([sys.executable, "-m", module, *argv]))
    os.environ.clear()
    os.environ.update(env)
    os.chdir(cwd)
    import importlib

    main = importlib.import_module(f"{module}.__main__").main
    main.main(args=argv, prog_name=f"python -m {module}")


@contextlib.contextmanager
def _main_module_hidden():
    """While a child is started: ``multiprocessing`` would have it re-run the caller's main
    script (a user's script that calls `valvebench.run` unguarded would run again in every
    service); a service needs nothing of it, so the script's path and name are not sent."""
    main = sys.modules.get("__main__")
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if main is not None and k in main.__dict__}
    for k in saved:
        setattr(main, k, None) if k == "__spec__" else delattr(main, k)
    try:
        yield
    finally:
        for k, v in saved.items():
            setattr(main, k, v)


class ServiceProcess:
    """One service forked from the fork server; ``args`` is its equivalent command line."""

    def __init__(self, args: list[str], env: dict[str, str], log_path: str | None = None) -> None:
        if args[1:2] != ["-m"]:
            raise ValueError(f"not a service command line: {args}")
        self.args = args
        self.returncode: int | None = None
        self._process = _fork_context().Process(target=_serve, args=(args[2], args[3:], env, os.getcwd(), log_path),
                                                name=args[2], daemon=True)
        with _main_module_hidden():
            self._process.start()
        self.pid = self._process.pid

    def poll(self) -> int | None:
        """The exit code (negative: the signal that ended it), or None while it runs."""
        self.returncode = self._process.exitcode
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        self._process.join(timeout)
        if self.poll() is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


__all__ = ["ServiceProcess", "start_fork_server"]
