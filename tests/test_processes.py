"""The process helpers of common/processes.py: a command's quick exit and work forked alongside.

Oracles: what the ordinary ``sys.exit`` does (the exit code, atexit handlers run, buffered
output written, a running thread waited for), and for `fork_call` the value the call returns,
or the failure of a child that raised or was killed, told apart.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from helpers import alive, wait_until


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=60)


def test_a_quick_exit_keeps_the_code_the_atexit_work_and_the_buffered_output() -> None:
    done = _python("""
        import atexit, sys
        from common.processes import exit_now
        atexit.register(lambda: print("atexit ran"))
        sys.stdout.write("buffered, no newline")
        exit_now(4)
        print("after the exit")
    """)
    assert done.returncode == 4
    assert done.stdout == "buffered, no newlineatexit ran\n"


@pytest.mark.parametrize(("code", "status", "stderr"), [(None, 0, ""), (0, 0, ""), ("bad input", 1, "bad input\n")])
def test_a_quick_exit_reads_its_code_as_sys_exit_does(code, status: int, stderr: str) -> None:
    done = _python(f"from common.processes import exit_now; exit_now({code!r})")
    assert (done.returncode, done.stderr) == (status, stderr)


def test_a_quick_exit_waits_for_a_running_thread_as_the_ordinary_exit_does() -> None:
    done = _python("""
        import threading, time
        from common.processes import exit_now
        threading.Thread(target=lambda: (time.sleep(0.3), print("the thread finished"))).start()
        exit_now(5)
    """)
    assert done.returncode == 5
    assert done.stdout == "the thread finished\n"


def test_a_forked_call_returns_its_value_from_this_process_memory() -> None:
    done = _python("""
        import os
        from common.processes import fork_call
        table = {"rows": list(range(1000))}  # not sent: the child has it
        child = fork_call(lambda: {"total": sum(table["rows"]), "pid": os.getpid()})
        value = child.result()
        print(value["total"], value["pid"] == child.pid != os.getpid())
    """)
    assert done.stdout == "499500 True\n", done.stderr


def test_a_forked_call_that_raises_or_is_killed_is_a_child_failure() -> None:
    done = _python("""
        import os, signal
        from common.processes import fork_call
        def fail():
            raise ValueError("no such plot")
        for call in (fail, lambda: os.kill(os.getpid(), signal.SIGKILL)):
            try:
                fork_call(call).result()
            except ChildProcessError as exc:
                print(exc.args[0].split(" ", 4)[-1])
    """)
    assert done.stdout == "exited with code 1\nwas killed by signal 9\n"
    assert "ValueError: no such plot" in done.stderr  # the child's traceback


def test_no_fork_while_another_thread_runs_or_zenoh_is_loaded() -> None:
    done = _python("""
        import sys, threading
        from common.processes import fork_call
        release = threading.Event()
        thread = threading.Thread(target=release.wait)
        thread.start()
        print(fork_call(lambda: 1))
        release.set()
        thread.join()
        print(fork_call(lambda: 1).result())
        import zenoh
        print(fork_call(lambda: 1))
    """)
    assert done.stdout == "None\n1\nNone\n", done.stderr


def test_a_process_made_ready_prepares_first_then_runs_one_call_on_data_made_since() -> None:
    done = _python("""
        import os
        from common.processes import fork_call, fork_ready
        def summed(rows):
            return {"total": sum(rows), "prepared": os.environ.get("PREPARED"), "pid": os.getpid()}
        ready = fork_ready(lambda: os.environ.update(PREPARED="in the child"))
        import zenoh  # this process may not fork from here on; the ready one still takes its call
        print(fork_call(lambda: 1))
        value = ready.call(summed, list(range(1000))).result()  # the rows are made after the fork: sent
        print(value["total"], value["prepared"], value["pid"] == ready.pid != os.getpid(), os.environ.get("PREPARED"))
    """)
    assert done.stdout == "None\n499500 in the child True None\n", done.stderr


def test_a_process_made_ready_and_never_called_ends_with_its_parent(tmp_path) -> None:
    pid_file = tmp_path / "pid"
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(f"""
        import pathlib, time
        from common.processes import fork_ready
        ready = fork_ready(lambda: time.sleep(60))  # still preparing when this process exits
        pathlib.Path({str(pid_file)!r}).write_text(str(ready.pid))
    """)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=60)
    assert done.returncode == 0
    child = int(pid_file.read_text())
    assert wait_until(lambda: not alive([child]), 10.0), "the ready process outlived its parent"
