"""MAVLink 2 signing: the secret key read from a file (``load_signing_key``), the signer of one
outgoing link (its link id, a strictly increasing timestamp) and the checker of incoming signed
frames (a good signature, a timestamp newer than the stream's last: no replay).
"""

from __future__ import annotations

import hashlib
import time

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z, MAVLink 2's signing epoch
REPLAY_WINDOW_10US = 60 * 100_000  # a new stream may start at most a minute behind the newest


def load_signing_key(path) -> bytes:
    """A 32-byte MAVLink 2 secret key from a file: 32 raw bytes, 64 hex digits, or else a
    passphrase whose SHA-256 is the key (what MAVProxy's ``signing setup`` does)."""
    with open(path, "rb") as fh:
        data = fh.read()
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    if not text:
        raise ValueError(f"{path}: empty signing key file")
    return hashlib.sha256(text).digest()


def _now_10us() -> int:
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


class Signer:
    """Signs outgoing frames of one link (its own link id, a strictly increasing timestamp)."""

    def __init__(self, key: bytes, link_id: int):
        self.key = key
        self.link_id = link_id & 0xFF
        self.timestamp = _now_10us()

    def sign(self, frame_wo_sig: bytes) -> bytes:
        self.timestamp = max(self.timestamp + 1, _now_10us())
        tail = bytes((self.link_id,)) + self.timestamp.to_bytes(6, "little")
        sig = hashlib.sha256(self.key + frame_wo_sig + tail).digest()[:6]
        return frame_wo_sig + tail + sig


class SignatureChecker:
    """Checks incoming signed frames: a good signature, and a timestamp newer than the last one
    accepted on that (system, component, link) stream. Only accepted frames move a stream's
    timestamp, so a forged frame (bad signature) can never lock the legitimate sender out."""

    def __init__(self, key: bytes):
        self.key = key
        self.last: dict[tuple[int, int, int], int] = {}
        self.newest = 0

    def check(self, raw: bytes, sysid: int, compid: int) -> str:
        """'ok', 'unsigned', 'bad_signature' or 'replay' for one whole frame."""
        if raw[0] != 0xFD or not raw[2] & 0x01 or len(raw) < 25:
            return "unsigned"
        link_id = raw[-13]
        ts = int.from_bytes(raw[-12:-6], "little")
        if hashlib.sha256(self.key + raw[:-6]).digest()[:6] != raw[-6:]:
            return "bad_signature"
        stream = (sysid, compid, link_id)
        last = self.last.get(stream)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + REPLAY_WINDOW_10US < self.newest:
            return "replay"
        self.last[stream] = ts
        if ts > self.newest:
            self.newest = ts
        return "ok"
