"""Does a gRPC server answer there? One gRPC call over HTTP/2, on the ``h2`` library.

``grpc_call`` opens a connection (cleartext h2c with prior knowledge, or TLS with ALPN ``h2``)
and lets ``h2`` (an ``H2Connection`` on the client side) send the client preface, its SETTINGS and
one gRPC request: no request message (a client-streaming call whose stream is empty), or one
length-prefixed message. Before one overall deadline it requires the server's SETTINGS frame
first (recognised from the first bytes, before ``h2`` sees them: ``h2`` would only report
something that is not HTTP/2 at all as a protocol error), then on the request's stream a response
with ``:status 200`` and a ``content-type`` of ``application/grpc``, ending with ``grpc-status 0``.
All HTTP/2 framing and HPACK coding is ``h2``'s and ``hpack``'s.

It is how ``twin.io.recording.check_viewer`` tells a Rerun viewer from anything else that listens,
and how ``twin.study.runner.check_ray_address`` checks a Ray GCS or Ray Client server.
"""

from __future__ import annotations

import socket
import ssl
import time

import h2.config
import h2.connection
import h2.events
import h2.exceptions
import hpack

SETTINGS = 0x4  # the HTTP/2 frame type a server's connection preface starts with (RFC 9113 3.4)


class NoAnswer(Exception):
    """Something accepted the connection but sent nothing conclusive before the deadline."""


class WrongAnswer(Exception):
    """Something answered, but not as a gRPC server that serves the call; str() says how."""


class GrpcStatus(WrongAnswer):
    """A gRPC server answered the call with a non-zero ``grpc-status`` (``code``, a string as
    sent, e.g. ``"12"`` UNIMPLEMENTED: it serves no such method)."""

    def __init__(self, message: str, code: str | None) -> None:
        super().__init__(message)
        self.code = code


def encode_field(name: str, value: str) -> bytes:
    """One header field as a complete HPACK block: a never-indexed literal, no Huffman coding
    (``hpack.Encoder``; valid on its own and next to any other such block)."""
    return hpack.Encoder().encode([hpack.NeverIndexedHeaderTuple(name, value)], huffman=False)


class HpackDecoder:
    """Decodes the header blocks of one connection, in order (they share the dynamic table):
    ``hpack.Decoder`` with a dynamic table of ``max_size`` bytes at most."""

    def __init__(self, max_size: int = 4096) -> None:
        self._decoder = hpack.Decoder()
        self._decoder.header_table_size = max_size
        self._decoder.max_allowed_table_size = max_size

    def decode(self, block: bytes) -> list[tuple[str, str]]:
        """The header fields of one block. Raises ValueError on a malformed one."""
        try:
            fields = self._decoder.decode(block, raw=True)
        except hpack.HPACKError as exc:
            raise ValueError(f"malformed HPACK block ({exc})") from None
        return [(bytes(n).decode("latin-1"), bytes(v).decode("latin-1")) for n, v in fields]


def _shown(value: str | None) -> str:
    """A value the peer sent, fit for a one-line message: quoted, escaped, at most 80 characters."""
    return "none" if value is None else repr(value[:80])


def _open(host: str, port: int, tls: bool, deadline: float) -> socket.socket:
    """Connect (OSError when nothing accepts) and, for TLS, shake hands asking for h2."""
    sock = socket.create_connection((host, port), timeout=max(deadline - time.monotonic(), 1e-3))
    if not tls:
        return sock
    ctx = ssl.create_default_context()
    ctx.set_alpn_protocols(["h2"])
    try:
        sock.settimeout(max(deadline - time.monotonic(), 1e-3))
        tsock = ctx.wrap_socket(sock, server_hostname=host)
    except TimeoutError:
        sock.close()
        raise NoAnswer from None
    except OSError as exc:
        sock.close()
        raise WrongAnswer(f"the TLS handshake failed ({exc})") from None
    if tsock.selected_alpn_protocol() != "h2":
        tsock.close()
        raise WrongAnswer("it does not offer HTTP/2 over TLS (ALPN h2)")
    return tsock


class _Socket:
    """A socket whose every send and receive is bounded by the one deadline."""

    def __init__(self, sock: socket.socket, deadline: float) -> None:
        self.sock, self.deadline = sock, deadline

    def _remaining(self) -> float:
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise NoAnswer
        return left

    def send(self, data: bytes) -> None:
        if not data:
            return
        self.sock.settimeout(self._remaining())
        try:
            self.sock.sendall(data)
        except TimeoutError:
            raise NoAnswer from None
        except OSError:
            raise WrongAnswer("it closed the connection") from None

    def recv(self) -> bytes:
        self.sock.settimeout(self._remaining())
        try:
            chunk = self.sock.recv(65536)
        except TimeoutError:
            raise NoAnswer from None
        except OSError:  # reset, or a TLS error
            raise WrongAnswer("it closed the connection") from None
        if not chunk:
            raise WrongAnswer("it closed the connection")
        return chunk


def _first_line(io: _Socket, buf: bytes) -> str:
    """What the peer sent up to its first line end (at most 80 bytes), for a message."""
    try:
        while b"\n" not in buf and len(buf) < 80:
            buf += io.recv()
    except (NoAnswer, WrongAnswer):
        pass
    return buf[:80].split(b"\n")[0].rstrip(b"\r").decode("ascii", "backslashreplace")


def grpc_call(
    host: str,
    port: int,
    path: str,
    timeout_s: float,
    tls: bool = False,
    empty_message: bool = False,
    message: bytes | None = None,
) -> None:
    """Make the gRPC call ``path`` (e.g. ``/pkg.Service/Method``) with no request message, or
    with one empty (all-default) protobuf message for a unary method (``empty_message``), or with
    one request message ``message`` (a serialized protobuf; it is sent after gRPC's 5-byte
    prefix: uncompressed, its length).

    Returns when the server answered it with ``grpc-status 0``, all within timeout_s.

    Raises:
        OSError: nothing accepted the TCP connection.
        NoAnswer: something accepted it but did not answer before the deadline.
        WrongAnswer: something answered, but not as a gRPC server that serves the call.
    """
    deadline = time.monotonic() + timeout_s
    if message is None and empty_message:
        message = b""
    sock = _open(host, port, tls, deadline)
    try:
        io = _Socket(sock, deadline)
        conn = h2.connection.H2Connection(h2.config.H2Configuration(client_side=True, header_encoding=None))
        conn.initiate_connection()
        authority = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        headers = [
            (":method", "POST"),
            (":scheme", "https" if tls else "http"),
            (":path", path),
            (":authority", authority),
            ("content-type", "application/grpc"),
            ("te", "trailers"),
        ]
        stream = conn.get_next_available_stream_id()
        conn.send_headers(stream, headers, end_stream=message is None)
        if message is not None:
            conn.send_data(stream, b"\x00" + len(message).to_bytes(4, "big") + message, end_stream=True)
        io.send(conn.data_to_send())
        # A server's first bytes are its SETTINGS frame: type (byte 3) 4, not an ACK, stream 0.
        buf = b""
        while len(buf) < 9:
            buf += io.recv()
        if buf[3] != SETTINGS or buf[4] & 0x1 or any(buf[5:9]):
            raise WrongAnswer(f"it answered {_first_line(io, buf)!r}, not with an HTTP/2 SETTINGS frame")
        _await_response(io, conn, stream, path, buf)
        try:
            conn.close_connection()  # GOAWAY, NO_ERROR: we are done
            io.send(conn.data_to_send())
        except (NoAnswer, WrongAnswer, h2.exceptions.ProtocolError):
            pass
    finally:
        sock.close()


def _await_response(
    io: _Socket, conn: h2.connection.H2Connection, stream: int, path: str, data: bytes
) -> None:
    """Feed what the server sends to ``h2`` until the call's stream ends; check its answer."""
    fields: dict[str, str] = {}  # the stream's last header block: the response's headers, then trailers
    while True:
        try:
            events = conn.receive_data(data)
        except h2.exceptions.ProtocolError as exc:
            raise WrongAnswer(f"it broke the HTTP/2 protocol ({type(exc).__name__}: {exc})") from None
        for ev in events:
            if isinstance(ev, h2.events.ConnectionTerminated):
                code = -1 if ev.error_code is None else int(ev.error_code)
                raise WrongAnswer(f"it refused the call {path} (HTTP/2 GOAWAY, error code {code})")
            if getattr(ev, "stream_id", stream) != stream:
                continue
            if isinstance(ev, h2.events.StreamReset):
                code = int(ev.error_code)
                raise WrongAnswer(f"it reset the call {path} (HTTP/2 RST_STREAM, error code {code})")
            if isinstance(ev, h2.events.DataReceived):
                conn.acknowledge_received_data(ev.flow_controlled_length, stream)
                fields = {}
            elif isinstance(ev, h2.events.ResponseReceived | h2.events.TrailersReceived):
                fields = {bytes(n).decode("latin-1"): bytes(v).decode("latin-1") for n, v in ev.headers}
            if isinstance(ev, h2.events.ResponseReceived):
                status, kind = fields.get(":status"), fields.get("content-type", "")
                if status != "200":
                    raise WrongAnswer(f"the call {path} got HTTP :status {_shown(status)}, not 200")
                if not kind.startswith("application/grpc"):
                    raise WrongAnswer(f"it answered content-type {_shown(kind)}, not application/grpc")
            if isinstance(ev, h2.events.StreamEnded):
                code, detail = fields.get("grpc-status"), fields.get("grpc-message", "")
                if code is None:
                    raise WrongAnswer(f"the call {path} ended without a gRPC status")
                if code != "0":
                    detail = f" ({_shown(detail)})" if detail else ""
                    raise GrpcStatus(f"the call {path} failed with grpc-status {_shown(code)}{detail}", code)
                return
        io.send(conn.data_to_send())  # SETTINGS and PING acknowledgements, window updates
        data = io.recv()
