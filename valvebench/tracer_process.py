"""A batch run's recording, written by a child process on the machine's other core.

`RerunTracer` does real work per message (a compact file's polyline knots and envelopes,
Arrow columns, the SDK's encoding): in the main job it cost as much as the simulation itself,
on the same core. `TracerProcess` is a `Tracer` that hands every message down a pipe to
``python -m valvebench.tracer_process``, which feeds them in the same order to a
`RerunTracer`: the recording is the one the run would have written itself, and the run goes
on while it is written.

- **Cheap to send**: the messages of every frame and event (`PACKED`) travel as msgpack, a
  frame's arrays as their raw bytes; anything else, pickled. Their pickles were most of what the
  recording cost the main job's run (0.3 s of some 3.6 s).

- **Bounded**: the run writes to the pipe as it takes the bytes, without waiting, and queues up
  to `BACKLOG_BYTES` ahead of the recorder (which starts about a second later than the run); it
  waits beyond.
- **Failures are the recorder's own**: a file that cannot be written, or a recorder that dies,
  is reported by `close` (``RuntimeError``/``OSError``, as `RerunTracer.close` reports them);
  the run itself never fails for it. A message the recorder cannot record (Rerun's SDK is strict
  here: a value it cannot convert raises, not only warns) is left out, counted, and reported by
  `close` as `RecordingIncomplete` (a ``RuntimeError``); the rest of the run is in the file.
- **Signals**: the recorder ignores SIGINT and SIGTERM (a Ctrl-C reaches the whole process group;
  the run closes the recording itself). When the run's process dies (SIGKILL), the recorder reads
  what reached the pipe, finishes the file with its footer and exits: what the run had queued
  beyond the pipe is lost.
"""

from __future__ import annotations

import collections
import functools
import os
import pickle
import select
import signal
import subprocess
import sys
import time
from typing import BinaryIO

import msgspec
import numpy as np

from common import messages
from common.processes import exit_now
from valvebench.rerun_adapter import RerunSinks, recorder_process

PIPE_BYTES = 1 << 20
"""The pipe to the recorder is grown to this (Linux allows 1 MiB by default): ten frames of 100 ms."""
BATCH_MESSAGES = 32
"""Per-event messages pickled together (their own pickle and write cost more than their share of a
batch); a frame is sent at once, with those before it."""
BACKLOG_BYTES = 256 << 20
"""Pickled messages the run may queue ahead of the recorder before it waits: the recorder takes
about a second to start (Rerun's import, the kernels' load), the main job makes some 85 MB of
frames a second, and the recorder catches up while the report and plots are written."""
CLOSE_TIMEOUT_S = 600.0
"""How long `close` waits for the recorder to write what it was sent and finish the file."""
PACKED = frozenset({messages.Frame, messages.GroundTruth, messages.EventEstimates, messages.EventCommand,
                    messages.SolenoidSchedule})
"""The messages sent as msgpack: a run's every frame and event (a few microseconds each, where their
pickles took tens). The rare ones (injections, acks, statistics maps) go pickled."""


class RecordingIncomplete(RuntimeError):
    """The recording was written to its end, without the messages the recorder could not record."""


class TracerProcess:
    """A `valvebench.rerun_adapter.Tracer` whose `RerunTracer` runs in a child process.

    The recorder starts at once and loads Rerun and its kernel while the caller goes on;
    `open` (or the arguments here) names the recording and where it goes.

    Parameters
    ----------
    recording_name : str, optional
        As for `RerunTracer`; with ``sinks``, the recording is opened at once.
    sinks : RerunSinks, optional
        As for `RerunTracer` (a file; a live viewer works too).
    """

    def __init__(self, recording_name: str | None = None, sinks: RerunSinks | None = None) -> None:
        self._batch: list[tuple] = []
        self._failure: str | None = None
        self._closed = False
        self._process = subprocess.Popen([sys.executable, "-m", "valvebench.tracer_process"],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        _grow(self._process.stdin)
        self._fd = self._process.stdin.fileno()
        os.set_blocking(self._fd, False)
        # written from this thread as the pipe takes it (a writer thread fought the run for the
        # GIL at every write and cost it a third of its speed)
        self._backlog: collections.deque[memoryview] = collections.deque()
        self._backlog_bytes = 0
        if recording_name is not None and sinks is not None:
            self.open(recording_name, sinks)

    def open(self, recording_name: str, sinks: RerunSinks) -> None:
        """Start the recording ``recording_name`` into ``sinks``; before any message."""
        self._send(("open", recording_name, sinks))

    def on_message(self, topic_name: str, msg: object) -> None:
        self._batch.append(_packed(topic_name, msg))
        # a frame goes at once: held back in a batch, ten frames and their 0.7 MB pickle kept the
        # plant from reusing hot memory, and it ran at half speed
        if len(self._batch) >= BATCH_MESSAGES or topic_name == "frame":
            self._flush()

    def begin_run(self, label: str) -> None:
        self._batch.append(("begin_run", label))
        self._flush()

    @property
    def backlog_bytes(self) -> int:
        """Bytes sent and not yet taken by the recorder's pipe."""
        return self._backlog_bytes

    def close(self) -> None:
        """Wait until the recorder has written everything and closed the file; raise as
        `RerunTracer.close` would if it could not (or if the recorder died)."""
        if self._closed:
            return
        self._closed = True
        self._batch.append(("close",))
        self._flush()
        self._pump(until_bytes=0, timeout_s=CLOSE_TIMEOUT_S)
        try:
            self._process.stdin.close()
        except OSError:
            pass
        try:
            reply = pickle.load(self._process.stdout)
        except (EOFError, pickle.UnpicklingError, OSError):
            reply = None
        try:
            code = self._process.wait(timeout=CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._process.kill()
            code = self._process.wait()
        if reply is None or reply[0] != "closed":
            failure = reply[1:] if reply is not None and reply[0] == "failed" else None
            if failure is None:
                raise RuntimeError(self._failure or f"the recorder process exited (code {code}) before it "
                                                    "closed the recording")
            kind, text = failure
            raise {"OSError": OSError, "Incomplete": RecordingIncomplete}.get(kind, RuntimeError)(text)

    def __enter__(self) -> TracerProcess:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _flush(self) -> None:
        if self._batch:
            batch, self._batch = self._batch, []
            self._send(("batch", batch))

    def _send(self, item: tuple) -> None:
        """Queue ``item`` for the recorder and write what the pipe takes now; wait only while more
        than `BACKLOG_BYTES` are queued."""
        if self._failure is not None:
            return  # the recorder is gone: the run goes on, close() says so
        data = memoryview(pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL))
        self._backlog.append(data)
        self._backlog_bytes += len(data)
        self._pump(until_bytes=BACKLOG_BYTES)

    def _pump(self, until_bytes: int, timeout_s: float | None = None) -> None:
        """Write queued bytes while the pipe takes them; then, while more than ``until_bytes`` are
        left, wait for the pipe (at most ``timeout_s``, then the recorder counts as stuck)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self._backlog and self._failure is None:
            head = self._backlog[0]
            try:
                written = os.write(self._fd, head)
            except BlockingIOError:
                if self._backlog_bytes <= until_bytes:
                    return
                wait = None if deadline is None else deadline - time.monotonic()
                if wait is not None and wait <= 0:
                    self._failure = "the recorder process stopped reading"
                    self._process.kill()
                    break
                select.select([], [self._fd], [], wait)
                continue
            except OSError as exc:
                self._failure = f"the recorder process stopped reading ({exc.strerror or exc})"
                break
            self._backlog_bytes -= written
            if written == len(head):
                self._backlog.popleft()
            else:
                self._backlog[0] = head[written:]
        if self._failure is not None:
            self._backlog.clear()
            self._backlog_bytes = 0


def _to_wire(value: object) -> object:
    """What msgpack cannot carry itself: an array as (dtype, raw bytes), a numpy scalar as its value."""
    if isinstance(value, np.ndarray):
        return value.dtype.str, memoryview(np.ascontiguousarray(value)).cast("B")
    if isinstance(value, np.generic):
        return value.item()
    raise NotImplementedError(f"no msgpack for {type(value).__name__}")


def _from_wire(kind: type, value: object) -> object:
    if kind is np.ndarray:
        return np.frombuffer(value[1], value[0])
    raise NotImplementedError(f"no msgpack for {kind.__name__}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_to_wire)


def _packed(topic_name: str, msg: object) -> tuple:
    """A message's entry in a batch: one of `PACKED` as msgpack, anything else as itself (pickled with the batch)."""
    if type(msg) in PACKED:
        try:
            return "packed", topic_name, type(msg).__name__, _ENCODER.encode(msg)
        except (TypeError, ValueError, OverflowError, NotImplementedError):
            pass  # a value msgpack cannot carry: the message goes pickled, and the recorder says what it made of it
    return "message", topic_name, msg


@functools.cache
def _decoder(name: str) -> msgspec.msgpack.Decoder:
    return msgspec.msgpack.Decoder(getattr(messages, name), dec_hook=_from_wire)


def _unpacked(name: str, data: bytes) -> object:
    """The message `_packed` sent: the same fields, an array read-only over the bytes that came."""
    return _decoder(name).decode(data)


def _take_packed(tracer, topic_name: str, name: str, data: bytes) -> None:
    tracer.on_message(topic_name, _unpacked(name, data))


def _grow(pipe: BinaryIO) -> None:
    """Make the pipe hold `PIPE_BYTES` (where the system allows it)."""
    try:
        import fcntl

        fcntl.fcntl(pipe.fileno(), getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
    except (ImportError, OSError):
        pass


def serve(source: BinaryIO, reply: BinaryIO) -> int:
    """The recorder's loop: build the `RerunTracer`, feed it every message in order, close it
    when told and reply how that went. When the run dies without a close (its end of the pipe
    closes first) the recording still gets what reached the pipe, and its footer."""
    from valvebench.rerun_adapter import RerunTracer, warm_up

    warm_up()  # while the run loads its scenario and kernels: before the first message, not after
    tracer = None
    outcome: tuple = ("closed",)
    lost = {"messages": 0, "first": ""}
    try:
        while True:
            try:
                item = pickle.load(source)
            except (EOFError, pickle.UnpicklingError):
                break  # the run died without a close (SIGKILL, mid-item perhaps): finish what came
            if item[0] == "open":
                tracer = RerunTracer(item[1], item[2])
                continue
            for entry in item[1]:
                if entry[0] == "packed":
                    _guarded(lost, "on " + entry[1], _take_packed, tracer, *entry[1:])
                elif entry[0] == "message":
                    _guarded(lost, "on " + entry[1], tracer.on_message, entry[1], entry[2])
                elif entry[0] == "begin_run":
                    _guarded(lost, "at a run's start", tracer.begin_run, entry[1])
            if item[1] and item[1][-1][0] == "close":
                break
        if tracer is not None:  # the file is finished even when the last of it could not be taken
            _guarded(lost, "at the close", tracer.close)
        if lost["messages"]:
            outcome = ("failed", "Incomplete", f"the recorder failed on {lost['messages']} message(s) and left out "
                                                 f"what they carried (the first {lost['first']}); the rest of the run "
                                                 "is in the file")
    except (OSError, RuntimeError, ValueError) as exc:  # the recording's own failures
        outcome = ("failed", "OSError" if isinstance(exc, OSError) else "RuntimeError", str(exc))
    except Exception as exc:  # noqa: BLE001 - a defect: its traceback goes to the run's stderr
        import traceback

        traceback.print_exc()
        outcome = ("failed", "RuntimeError", f"the recorder failed: {type(exc).__name__}: {exc}")
    code = 0 if outcome[0] == "closed" else 1
    try:
        pickle.dump(outcome, reply)
        reply.flush()
    except OSError:  # the run is gone (killed): nobody to tell, and nothing to say at exit either
        os._exit(code)
    return code


def _guarded(lost: dict, where: str, call, *args) -> None:
    """``call(*args)`` into the recording. What it cannot record (the SDK, strict here, could not convert a
    value) is counted in ``lost`` and the recording goes on; the first failure's traceback goes to the
    run's stderr. A file that cannot be written fails the whole recording (raised)."""
    try:
        call(*args)
    except OSError:
        raise
    except Exception as exc:  # noqa: BLE001 - one message lost, the rest recorded; close() reports it
        if not lost["messages"]:
            import traceback

            traceback.print_exc()
            lost["first"] = f"{where}: {type(exc).__name__}: {exc}"
        lost["messages"] += 1


def main() -> None:
    # the run closes the recording on Ctrl-C and SIGTERM (a signal to the whole process group
    # reaches this process too); when the run dies, the pipe's end is this one's signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    recorder_process()
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # whatever the SDK prints goes to the run's stderr, not into the reply
    exit_now(serve(stdin, stdout))  # the file is closed: the run waits for this exit, not for a teardown


if __name__ == "__main__":
    main()
