"""Telemetry logs (.tlog), pymavlink's format: each record is an 8-byte big-endian timestamp in
µs since the Unix epoch (the ground station's receive time) followed by one whole MAVLink frame.
``mavlogdump.py``, MAVProxy and MAVExplorer read these files; a file cut short by a kill is
still valid up to its last whole record."""

from __future__ import annotations

import struct
import time
from pathlib import Path

_TS = struct.Struct(">Q")


class TlogWriter:
    def __init__(self, path, flush_every: int = 256):
        self.path = Path(path)
        self.fh = open(self.path, "wb")
        self.records = 0
        self._since_flush = 0
        self.flush_every = flush_every

    def write_frames(self, frames, t_us: int | None = None) -> None:
        """Append whole MAVLink frames (bytes), all stamped ``t_us`` (default: now)."""
        ts = _TS.pack(int(time.time() * 1e6) if t_us is None else int(t_us))
        self.fh.write(b"".join(ts + f for f in frames))
        self.records += len(frames)
        self._since_flush += 1
        if self._since_flush >= self.flush_every:
            self.fh.flush()
            self._since_flush = 0

    def close(self) -> None:
        if not self.fh.closed:
            self.fh.close()


def read_tlog(path) -> list[tuple[int, bytes]]:
    """(timestamp µs, frame bytes) of every whole record, using pymavlink's tlog reader's rule:
    a timestamp, then the frame whose length its header gives."""
    data = Path(path).read_bytes()
    out, i, n = [], 0, len(data)
    while i + 8 < n:
        (ts,) = _TS.unpack_from(data, i)
        j = i + 8
        magic = data[j]
        if magic == 0xFD:
            if j + 3 > n:
                break
            size = 12 + data[j + 1] + (13 if data[j + 2] & 1 else 0)
        elif magic == 0xFE:
            size = 8 + data[j + 1]
        else:
            break
        if j + size > n:
            break
        out.append((ts, data[j : j + size]))
        i = j + size
    return out
