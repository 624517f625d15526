"""``mav-gs keygen``: a signing key file that the swarm, ``mav-gs fly`` and MAVProxy read as one
key (SHA-256 of a random passphrase), private and never overwritten."""

import hashlib
import stat

from ground_station.cli import main
from sitl.mavlink_io import load_signing_key


def test_keygen_makes_a_private_key_that_mavproxy_and_the_swarm_share(tmp_path, capsys):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    assert main(["keygen", "--out", str(a)]) == 0 and main(["keygen", "--out", str(b)]) == 0
    assert stat.S_IMODE(a.stat().st_mode) == 0o600
    phrase = a.read_text().strip()
    assert len(phrase) == 32 and int(phrase, 16) >= 0
    # MAVProxy's `signing setup PASSPHRASE` key is the passphrase's SHA-256: the same as ours.
    assert load_signing_key(a) == hashlib.sha256(phrase.encode()).digest()
    assert load_signing_key(a) != load_signing_key(b)
    before = a.read_bytes()
    assert main(["keygen", "--out", str(a)]) == 2
    assert "exists" in capsys.readouterr().err and a.read_bytes() == before
