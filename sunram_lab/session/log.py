"""The session's append-only event log: JSON lines that survive a crash.

Every command sent, every ACK / NACK / DONE, every frame's geometry and timestamp, every
estimate and decision is one line ``{"seq", "t_mono_s", "t_wall", "kind", ...}`` in
``<dir>/events.jsonl``; each line is flushed and fsynced before ``append`` returns, so nothing
acknowledged is lost when the process dies. Frame pixels go to ``<dir>/frames/<seq>.npz``
(compressed, fsynced before the event that names them), named by the event that logged
them. ``read_events`` reads a log back and
tolerates a last line cut by a crash (it is dropped, and counted).

>>> import tempfile
>>> log = EventLog(tempfile.mkdtemp())
>>> log.append("command", steps=[1, 2, 3, 4, -5])["seq"]
0
>>> [e["kind"] for e in read_events(log.folder)]
['command']
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

__all__ = ["EventLog", "read_events", "LOG_NAME"]

LOG_NAME = "events.jsonl"


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


class EventLog:
    """Append-only JSON-lines log in ``folder`` (created); continues an existing log's numbering.

    Parameters
    ----------
    folder : the session's log folder.
    fsync : fsync after every line (default); off only for throw-away logs in benchmarks.
    """

    def __init__(self, folder, fsync: bool = True):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "frames").mkdir(exist_ok=True)
        self.path = self.folder / LOG_NAME
        self.fsync = fsync
        self._observers: list = []
        if self.path.exists():
            data = self.path.read_bytes()
            if data and not data.endswith(b"\n"):  # a line cut by a crash never happened
                with open(self.path, "r+b") as fh:
                    fh.truncate(data.rfind(b"\n") + 1)
        existing = read_events(self.folder) if self.path.exists() else []
        self._seq = existing[-1]["seq"] + 1 if existing else 0
        self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - held for the session

    def append(self, kind: str, *, sync: bool = True, **fields) -> dict:
        """Write one event and make it durable; returns the event as written.

        ``sync=False`` flushes the line to the operating system without the fsync (it survives
        the process being killed, not a power cut); the next synced line makes it durable too.
        The wire's frames and clock readings go this way, every command synced."""
        event = {"seq": self._seq, "t_mono_s": time.monotonic(), "t_wall": time.time()}
        event["kind"] = kind
        event.update(_jsonable(fields))
        self._fh.write(json.dumps(event, allow_nan=False) + "\n")
        self._fh.flush()
        if self.fsync and sync:
            os.fsync(self._fh.fileno())
        self._seq += 1
        for callback in self._observers:
            callback(event)
        return event

    def observe(self, callback) -> None:
        """Call ``callback(event)`` after every event written (a live plot, a drill's trigger)."""
        self._observers.append(callback)

    def save_frame(self, pixels, kind: str = "frame", **fields) -> dict:
        """Log a frame's geometry and timestamp (a ``kind`` event: the loop's frames are
        "frame"), its pixels in ``frames/<seq>.npz`` (written and fsynced before the event that
        names it, when the log fsyncs)."""
        name = f"frames/{self._seq:06d}.npz"
        with open(self.folder / name, "wb") as fh:
            np.savez_compressed(fh, pixels=np.asarray(pixels))
            fh.flush()
            if self.fsync:
                os.fsync(fh.fileno())
        return self.append(kind, pixels_file=name, **fields)

    @property
    def closed(self) -> bool:
        return self._fh.closed

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_events(folder) -> list[dict]:
    """The events of the log in ``folder``, in order; a last line cut by a crash is dropped."""
    path = Path(folder) / LOG_NAME
    if not path.is_file():
        raise FileNotFoundError(
            f"no session log at {path}; give the folder a session was logged to (--log DIR)"
        )
    events = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for n, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError:
            if n == len(lines) - 1:
                break  # the process died while writing this line: it never happened
            raise ValueError(f"{path}: line {n + 1} is not JSON; the log is damaged") from None
    return events
