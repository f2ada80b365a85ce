"""``--connect``'s viewer check (twin.recording.check_viewer) against real sockets and a real server.

Whatever listens at the URL must answer as a Rerun viewer (gRPC over HTTP/2, the message proxy's
WriteMessages call served with grpc-status 0) within the timeout; a silent socket, a web server,
a socket that hangs up, nothing at all or a malformed URL is one ValueError line naming --connect
and the URL, and the check returns within its deadline. A headless ``rerun --save`` passes.
"""

from __future__ import annotations

import http.server
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from twin import cli
from twin.grpc_probe import HpackDecoder, encode_field
from twin.recording import check_viewer, rerun_cli

RERUN_CLI = rerun_cli()
ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 1.0
SLACK_S = 2.0  # a slow, shared machine: the check may overrun its deadline by this much at most


def _url(port: int) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(handle: Callable[[socket.socket], None]) -> Iterator[int]:
    """A TCP listener on 127.0.0.1 whose every connection goes to handle; yields its port."""
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(0.1)
    stop = threading.Event()
    held: list[socket.socket] = []

    def accept() -> None:
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            held.append(conn)
            threading.Thread(target=handle, args=(conn,), daemon=True).start()

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield server.getsockname()[1]
    finally:
        stop.set()
        thread.join(timeout=5)
        server.close()
        for conn in held:
            conn.close()


def _silent(conn: socket.socket) -> None:
    """Accepts and never writes (the connection stays open until the test ends)."""


def _http_400(conn: socket.socket) -> None:
    conn.settimeout(5)
    try:
        conn.recv(4096)
        conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
    except OSError:
        pass
    conn.close()


def _hang_up(conn: socket.socket) -> None:
    conn.close()


@pytest.fixture
def silent_port() -> Iterator[int]:
    yield from _serve(_silent)


@pytest.fixture
def http_400_port() -> Iterator[int]:
    yield from _serve(_http_400)


@pytest.fixture
def hang_up_port() -> Iterator[int]:
    yield from _serve(_hang_up)


@pytest.fixture
def web_server_port() -> Iterator[int]:
    """Python's own web server (http.server): it answers an HTTP/2 preface with an error page."""

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, format: str, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server.server_address[1]
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


def _refused(url: str, timeout_s: float = TIMEOUT_S) -> str:
    """check_viewer's one-line message for url; it must come within the deadline."""
    t0 = time.monotonic()
    with pytest.raises(ValueError) as exc:
        check_viewer(url, timeout_s=timeout_s)
    elapsed = time.monotonic() - t0
    assert elapsed < timeout_s + SLACK_S, f"the check took {elapsed:.1f} s"
    message = str(exc.value)
    assert "\n" not in message and message.startswith(f"--connect {url}: "), message
    return message


# ------------------------------------------------------------------ not a Rerun viewer


def test_a_silent_listener_is_refused_within_the_timeout(silent_port: int) -> None:
    t0 = time.monotonic()
    message = _refused(_url(silent_port))
    assert time.monotonic() - t0 >= TIMEOUT_S * 0.9  # it did wait for an answer
    assert message == (
        f"--connect {_url(silent_port)}: something listens there but does not answer as a Rerun "
        "viewer (gRPC over HTTP/2) within 1 s"
    )


def test_the_timeout_is_a_parameter(silent_port: int) -> None:
    t0 = time.monotonic()
    assert _refused(_url(silent_port), timeout_s=0.3).endswith("within 0.3 s")
    assert time.monotonic() - t0 < TIMEOUT_S


def test_an_http1_server_is_refused(http_400_port: int) -> None:
    message = _refused(_url(http_400_port))
    assert "does not answer as a Rerun viewer" in message
    assert "'HTTP/1.1 400 Bad Request'" in message


def test_a_web_server_is_refused(web_server_port: int) -> None:
    message = _refused(_url(web_server_port))
    assert "does not answer as a Rerun viewer" in message
    assert message.endswith("not with an HTTP/2 SETTINGS frame"), message


def test_a_listener_that_hangs_up_is_refused(hang_up_port: int) -> None:
    message = _refused(_url(hang_up_port))
    assert message.endswith("it closed the connection"), message


def test_nothing_listening_is_refused() -> None:
    url = _url(_free_port())
    assert _refused(url) == f"--connect {url}: no Rerun viewer is listening there (start one with `rerun`)"


@pytest.mark.parametrize(
    "url",
    [
        "http://nohost",
        "rerun+http://127.0.0.1/proxy",  # no port
        "rerun+http://127.0.0.1:99999/proxy",  # port out of range
        "rerun+http://127.0.0.1:port/proxy",
        "rerun+http://[::1/proxy",  # urlsplit's own ValueError
        "rerun+http://127.0.0.1:9876",  # no /proxy: rr.GrpcSink refuses it
        "rerun+grpc://127.0.0.1:9876/proxy",
        "",
    ],
)
def test_a_malformed_url_is_refused(url: str) -> None:
    assert (
        _refused(url) == f"--connect {url}: expected a Rerun gRPC URL like rerun+http://127.0.0.1:9876/proxy"
    )


# ------------------------------------------------------------------ a real Rerun server


@pytest.fixture(scope="module")
def rerun_server(tmp_path_factory) -> Iterator[int]:
    """A headless Rerun gRPC server as tests/test_recording.py starts one (``rerun --save``)."""
    if RERUN_CLI is None:
        pytest.skip("the rerun CLI comes with rerun-sdk")
    port = _free_port()
    live = tmp_path_factory.mktemp("viewer") / "live.rrd"
    server = subprocess.Popen(
        [RERUN_CLI, "--save", str(live), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the rerun script starts the real viewer as its child: stop both
    )
    try:
        deadline = time.monotonic() + 30
        while True:  # until it accepts connections
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert server.poll() is None and time.monotonic() < deadline, "rerun did not start"
                time.sleep(0.1)
        yield port
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)


def test_a_headless_rerun_server_passes(rerun_server: int) -> None:
    t0 = time.monotonic()
    check_viewer(_url(rerun_server), timeout_s=TIMEOUT_S)
    check_viewer(f"rerun+http://localhost:{rerun_server}/proxy/", timeout_s=TIMEOUT_S)
    assert time.monotonic() - t0 < 2 * TIMEOUT_S


def test_tls_to_a_cleartext_rerun_server_is_refused(rerun_server: int) -> None:
    """rerun+https:// (and rerun://) mean TLS: a cleartext server does not answer that."""
    url = f"rerun+https://127.0.0.1:{rerun_server}/proxy"
    assert "TLS handshake failed" in _refused(url)


# ------------------------------------------------------------------ HPACK (RFC 7541 Appendix C)


def test_hpack_decodes_the_rfc_examples() -> None:
    """C.4 (requests, Huffman) and C.6 (responses, Huffman, a 256-byte table with evictions)."""
    dec = HpackDecoder()
    assert dec.decode(bytes.fromhex("828684418cf1e3c2e5f23a6ba0ab90f4ff")) == [
        (":method", "GET"),
        (":scheme", "http"),
        (":path", "/"),
        (":authority", "www.example.com"),
    ]
    assert dec.decode(bytes.fromhex("828684be5886a8eb10649cbf"))[-1] == ("cache-control", "no-cache")
    assert dec.decode(bytes.fromhex("828785bf408825a849e95ba97d7f8925a849e95bb8e8b4bf")) == [
        (":method", "GET"),
        (":scheme", "https"),
        (":path", "/index.html"),
        (":authority", "www.example.com"),
        ("custom-key", "custom-value"),
    ]
    dec = HpackDecoder(max_size=256)
    first = dec.decode(
        bytes.fromhex(
            "488264025885aec3771a4b6196d07abe941054d444a8200595040b8166e082a62d1bff"
            "6e919d29ad171863c78f0b97c8e9ae82ae43d3"
        )
    )
    assert first == [
        (":status", "302"),
        ("cache-control", "private"),
        ("date", "Mon, 21 Oct 2013 20:13:21 GMT"),
        ("location", "https://www.example.com"),
    ]
    assert dec.decode(bytes.fromhex("4883640effc1c0bf")) == [(":status", "307"), *first[1:]]


def test_hpack_reads_what_the_probe_sends() -> None:
    long = "h" * 300  # a length past the 7-bit prefix
    block = encode_field(":authority", long) + encode_field("te", "trailers")
    assert HpackDecoder().decode(block) == [(":authority", long), ("te", "trailers")]


# ------------------------------------------------------------------ the CLI


def test_cli_run_connecting_to_a_silent_listener_is_bad_input(
    silent_port: int, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(ROOT)
    url = _url(silent_port)
    t0 = time.monotonic()
    code = cli.main(
        ["run", "scenarios/pool_line.toml", "--no-record", "--connect", url, "--out", str(tmp_path / "o")]
    )
    elapsed = time.monotonic() - t0
    captured = capsys.readouterr()
    assert code == 2, captured.err
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "--connect" in lines[0] and url in lines[0], captured.err
    assert "does not answer as a Rerun viewer" in lines[0]
    assert captured.out == ""
    assert list(tmp_path.iterdir()) == []
    assert elapsed < 3.0 + SLACK_S + 10  # the default 3 s check, plus the scenario's loading
