"""The rerun viewer on loopback (issue 13, item 7): ``mav-gs view`` builds a viewer command bound
to 127.0.0.1, the viewer it starts listens on nothing else, and no command the project documents
or prints opens a recording with rerun's default bind address (0.0.0.0)."""

from __future__ import annotations

import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ground_station.view_cmd import viewer_argv

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}

# Flags that make rerun serve beyond the viewer's own gRPC server; mav-gs view passes none.
SERVING_FLAGS = ("--web-viewer", "--serve-web", "--serve-grpc", "--connect", "--web-viewer-port")


def mav_gs(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ground_station.cli", *args],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,
    )


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A small .rrd (one point), written by the pinned rerun SDK."""
    import rerun as rr

    path = tmp_path_factory.mktemp("rrd") / "tiny.rrd"
    rec = rr.RecordingStream("mavswarm-test", recording_id="view-test")
    rec.save(path)
    rec.log("world/point", rr.Points2D([[0.0, 0.0]]))
    rec.flush()
    rec.disconnect()
    return path


def test_viewer_command_binds_loopback_and_serves_nothing_else(tmp_path):
    argv = viewer_argv([tmp_path / "a.rrd", Path("-odd name.rrd")], port=19876)
    assert argv[:3] == [sys.executable, "-m", "rerun_cli"]  # the pinned SDK's own viewer binary
    options = argv[3 : argv.index("--")]
    assert options == ["--bind", "127.0.0.1", "--port", "19876"]
    assert not set(argv) & set(SERVING_FLAGS)
    # Files come after "--" and absolute: none can be read as an option or a URL.
    assert argv[argv.index("--") + 1 :] == [str(tmp_path / "a.rrd"), str(Path.cwd() / "-odd name.rrd")]


def test_mav_gs_view_help_and_print_command(recording):
    r = mav_gs("view", "--help")
    assert r.returncode == 0 and "usage: mav-gs view" in r.stdout and "127.0.0.1" in r.stdout
    r = mav_gs("view", str(recording), "--print-command")
    assert r.returncode == 0, r.stderr
    assert shlex.split(r.stdout) == viewer_argv([recording])


def test_mav_gs_view_refuses_a_missing_file_and_a_bad_port(tmp_path, recording):
    r = mav_gs("view", str(recording), str(tmp_path / "nope.rrd"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.splitlines() == [
        f"mav-gs: error: {tmp_path / 'nope.rrd'}: no such recording (give .rrd files, "
        "e.g. runs/demo/flight/flight.rrd)"
    ]
    r = mav_gs("view", str(recording), "--port", "70000")
    assert r.returncode == 2 and r.stderr == "mav-gs: error: --port must be in 1..65535, got 70000\n"


def test_installed_rerun_binds_every_interface_unless_told():
    """Why the flag is needed, and that the pinned rerun still spells it --bind."""
    r = subprocess.run(
        [sys.executable, "-m", "rerun_cli", "--help"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    bind = r.stdout[r.stdout.index("--bind <BIND>") :].split("\n\n  ")[0]
    assert "[default: 0.0.0.0]" in bind


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tree(pid: int) -> list[int]:
    """pid and all its descendants."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                todo += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                pass
    return out


def _socket_inodes(pids: list[int]) -> set[str]:
    inodes = set()
    for p in pids:
        for fd in Path(f"/proc/{p}/fd").glob("*"):
            try:
                link = os.readlink(fd)
            except OSError:
                continue
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    return inodes


def _address(hex_addr: str) -> str:
    ip, port = hex_addr.split(":")
    raw = bytes.fromhex(ip)
    if len(raw) == 4:
        host = socket.inet_ntop(socket.AF_INET, raw[::-1])
    else:  # /proc/net/tcp6: four little-endian 32-bit words
        host = socket.inet_ntop(socket.AF_INET6, b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4)))
    return f"{host}:{int(port, 16)}"


def _serving(inodes: set[str]) -> list[str]:
    """'proto host:port' of every listening TCP socket and bound UDP socket among ``inodes``."""
    found = []
    for proto, listening in (("tcp", "0A"), ("tcp6", "0A"), ("udp", "07"), ("udp6", "07")):
        try:
            lines = Path(f"/proc/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if cols[9] in inodes and cols[3] == listening:
                found.append(f"{proto} {_address(cols[1])}")
    return found


def test_the_viewer_listens_on_loopback_only(recording):
    """Start the viewer as mav-gs view does (headless: no display here) and read every socket it
    and its children serve on: only the gRPC server, on 127.0.0.1."""
    port = _free_port()
    argv = viewer_argv([recording], port=port)
    argv.insert(argv.index("--"), "--headless")
    proc = subprocess.Popen(
        argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        serving: list[str] = []
        deadline = time.monotonic() + 30
        while not serving and time.monotonic() < deadline and proc.poll() is None:
            serving = _serving(_socket_inodes(_tree(proc.pid)))
            time.sleep(0.01)
        time.sleep(0.2)  # anything else it opens, it opens at start-up beside the gRPC server
        serving = sorted(set(serving) | set(_serving(_socket_inodes(_tree(proc.pid)))))
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert serving == [f"tcp 127.0.0.1:{port}"]


# ----------------------------------------------------------------------------------------------
# Every documented or printed viewer command
# ----------------------------------------------------------------------------------------------
# "rerun" followed by arguments, up to the end of the command: a backtick, quote, bracket, shell
# operator (a redirection's /dev/null is not a file to open) or line end.
_RERUN = re.compile(r"(?<![\w./+-])rerun\s+(?P<args>[^`'\"()<>|;&\n]*)")
_FILE_LIKE = re.compile(r"\.rrd|/|\{|^FILES?$|^PATH$")
# Known and left to their owner: none (the generated reports say `mav-gs view reproduction.rrd`).
KNOWN_ELSEWHERE: list[tuple[str, str]] = []


def rerun_commands_off_loopback(text: str) -> list[str]:
    """Each ``rerun ...`` in ``text`` that opens or serves a recording without ``--bind 127.0.0.1``:
    a command, that is ``rerun`` whose first argument is an option or a file (prose such as "the
    rerun viewer exited" is not one), with a file or a serving flag among its arguments."""
    bad = []
    for m in _RERUN.finditer(text):
        tokens = m.group("args").split()
        if not tokens or not (tokens[0].startswith("-") or _FILE_LIKE.search(tokens[0])):
            continue
        opens = any(_FILE_LIKE.search(t) for t in tokens) or any(t in SERVING_FLAGS for t in tokens)
        bound = any(tokens[i : i + 2] == ["--bind", "127.0.0.1"] for i in range(len(tokens)))
        if opens and not bound:
            bad.append(f"rerun {m.group('args').strip()}")
    return bad


def test_the_scan_finds_what_it_must():
    assert rerun_commands_off_loopback("Open it with `rerun runs/demo/flight/flight.rrd`.") == [
        "rerun runs/demo/flight/flight.rrd"
    ]
    assert rerun_commands_off_loopback('print(f"(open with: rerun {path})")') == ["rerun {path}"]
    assert rerun_commands_off_loopback("`rerun --serve-web`") == ["rerun --serve-web"]
    assert rerun_commands_off_loopback("`rerun FILE`, `rerun --bind 127.0.0.1 FILE`") == ["rerun FILE"]
    for fine in (
        "`rerun --bind 127.0.0.1 runs/x.rrd`",
        "rerun the commands to get yours",
        "rerun (.rrd) writers",
        "rerun analytics disable >/dev/null 2>&1",
        "import rerun as rr",
        "python -m rerun_cli --bind 127.0.0.1",
        "rerun recording: fitness curves",
        "`mav-gs view runs/demo/flight/flight.rrd`",
        'print(f"the rerun viewer exited with status {status}")',
    ):
        assert rerun_commands_off_loopback(fine) == [], fine


def test_no_documented_or_printed_command_opens_a_recording_off_loopback():
    """README, docs, scripts, every message in the code and the report's sentence templates (*.toml)
    (tests aside: they quote bad commands)."""
    files = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "*.md", "*.py", "*.sh", "*.toml"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert "README.md" in files and "ground_station/demo_cmd.py" in files
    found = []
    for name in files:
        if (
            name.startswith("tests/") or not (REPO / name).is_file()
        ):  # tests quote bad commands; deleted files
            continue
        for command in rerun_commands_off_loopback((REPO / name).read_text(encoding="utf-8")):
            found.append((name, command))
    assert sorted(set(found)) == KNOWN_ELSEWHERE


def test_replay_prints_the_loopback_viewer_command(tmp_path, capsys):
    from autopilot.genome_file import GenomeFile, save_genome
    from autopilot.network import layout_for
    from ground_station.cli import main

    lay = layout_for(False)
    genome = save_genome(tmp_path / "g.npz", GenomeFile(genome=[0.1] * lay.genome_length, layout=lay))
    assert main(["replay", str(genome), "--map", "plain", "--record", str(tmp_path / "rec")]) == 0
    out = capsys.readouterr().out
    assert f"(open with: mav-gs view {tmp_path / 'rec' / 'flight.rrd'})" in out
    assert rerun_commands_off_loopback(out) == []
