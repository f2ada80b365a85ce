"""Does a gRPC server answer there? One gRPC call over HTTP/2, standard library only.

``grpc_call`` opens a connection (cleartext h2c with prior knowledge, or TLS with ALPN ``h2``),
sends the HTTP/2 client preface, an empty SETTINGS frame and one gRPC request with no message
(a HEADERS frame with END_STREAM: a client-streaming call whose stream is empty), and requires,
before one overall deadline: the server's SETTINGS frame first, then on the request's stream a
response with ``:status 200`` and a ``content-type`` of ``application/grpc``, ending with
``grpc-status 0``. The request's header fields are sent as literals without indexing and without
Huffman coding (always valid HPACK); the response is decoded in full (RFC 7541: static and dynamic
tables, integer and Huffman coding).

It is how ``twin.recording.check_viewer`` tells a Rerun viewer from anything else that listens.
"""

from __future__ import annotations

import socket
import ssl
import struct
import time

PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
# Frame types and flags (RFC 9113 section 6).
DATA, HEADERS, RST_STREAM, SETTINGS, PING, GOAWAY, CONTINUATION = 0x0, 0x1, 0x3, 0x4, 0x6, 0x7, 0x9
END_STREAM, ACK, END_HEADERS, PADDED, PRIORITY = 0x1, 0x1, 0x4, 0x8, 0x20
MAX_FRAME = 16384  # SETTINGS_MAX_FRAME_SIZE's default, which this client never raises
STREAM = 1  # the one request's stream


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


# ---------------------------------------------------------------------------------------- HPACK

# RFC 7541 Appendix A: the static table, indices 1..61.
STATIC_TABLE: tuple[tuple[str, str], ...] = (
    (":authority", ""), (":method", "GET"), (":method", "POST"), (":path", "/"),
    (":path", "/index.html"), (":scheme", "http"), (":scheme", "https"), (":status", "200"),
    (":status", "204"), (":status", "206"), (":status", "304"), (":status", "400"),
    (":status", "404"), (":status", "500"), ("accept-charset", ""),
    ("accept-encoding", "gzip, deflate"), ("accept-language", ""), ("accept-ranges", ""),
    ("accept", ""), ("access-control-allow-origin", ""), ("age", ""), ("allow", ""),
    ("authorization", ""), ("cache-control", ""), ("content-disposition", ""),
    ("content-encoding", ""), ("content-language", ""), ("content-length", ""),
    ("content-location", ""), ("content-range", ""), ("content-type", ""), ("cookie", ""),
    ("date", ""), ("etag", ""), ("expect", ""), ("expires", ""), ("from", ""), ("host", ""),
    ("if-match", ""), ("if-modified-since", ""), ("if-none-match", ""), ("if-range", ""),
    ("if-unmodified-since", ""), ("last-modified", ""), ("link", ""), ("location", ""),
    ("max-forwards", ""), ("proxy-authenticate", ""), ("proxy-authorization", ""), ("range", ""),
    ("referer", ""), ("refresh", ""), ("retry-after", ""), ("server", ""), ("set-cookie", ""),
    ("strict-transport-security", ""), ("transfer-encoding", ""), ("user-agent", ""),
    ("vary", ""), ("via", ""), ("www-authenticate", ""),
)  # fmt: skip

# RFC 7541 Appendix B: the Huffman code's length in bits for each symbol 0..256 (256 is EOS),
# one letter a symbol, "a" = 5 bits ... "z" = 30 bits. The code is canonical (codes of one length
# are consecutive in symbol order, shorter codes first), so the lengths define it.
_HUFFMAN_LENGTHS = (
    "isxxxxxxxtzxxzxxxxxxxxzxxxxxxxxx"  # 0-31
    "bffhibdgffdgdbbbaaabbbbbbbcdkbhf"  # 32-63:  ' ' .. '?'
    "ibccccccccccccccccccccccdcdioijb"  # 64-95:  '@' .. '_'
    "kabababbbaccbbbabcbaabccccckgjix"  # 96-127: '`' .. DEL
    "prpprrrsrssssststtrstssssqrsrsst"  # 128-159
    "rqprrssqsrrtqrssqqrqsrssprrrsrrs"  # 160-191
    "vvporsruvvvwwvtuoqvwwvwtqqvvxwww"  # 192-223
    "ptpqrqqsrruuttvsvwvvwwwwwxwwwwwv"  # 224-255
    "z"  # 256: EOS
)


def _huffman_codes() -> dict[tuple[int, int], int]:
    """(length, code) -> symbol, built canonically from the lengths."""
    lengths = [ord(c) - ord("a") + 5 for c in _HUFFMAN_LENGTHS]
    codes, code, prev = {}, 0, min(lengths)
    for sym in sorted(range(len(lengths)), key=lambda s: (lengths[s], s)):
        code <<= lengths[sym] - prev
        prev = lengths[sym]
        codes[(prev, code)] = sym
        code += 1
    return codes


_HUFFMAN = _huffman_codes()
_EOS = 256


def huffman_decode(data: bytes) -> bytes:
    """RFC 7541 section 5.2. Raises ValueError on EOS, or padding that is not a prefix of EOS."""
    out = bytearray()
    code = n = 0
    for byte in data:
        for shift in range(7, -1, -1):
            code, n = (code << 1) | ((byte >> shift) & 1), n + 1
            sym = _HUFFMAN.get((n, code))
            if sym is not None:
                if sym == _EOS:
                    raise ValueError("Huffman string holds EOS")
                out.append(sym)
                code = n = 0
            elif n > 30:
                raise ValueError("not a Huffman code")
    if n > 7 or code != (1 << n) - 1:
        raise ValueError("bad Huffman padding")
    return bytes(out)


def encode_int(value: int, prefix_bits: int, first: int = 0) -> bytes:
    """RFC 7541 section 5.1: value with a prefix_bits prefix; first holds the byte's high bits."""
    limit = (1 << prefix_bits) - 1
    if value < limit:
        return bytes([first | value])
    out = bytearray([first | limit])
    value -= limit
    while value >= 128:
        out.append(0x80 | (value & 0x7F))
        value >>= 7
    out.append(value)
    return bytes(out)


def encode_field(name: str, value: str) -> bytes:
    """A literal header field without indexing, new name, neither string Huffman coded."""
    n, v = name.encode(), value.encode()
    return b"\x00" + encode_int(len(n), 7) + n + encode_int(len(v), 7) + v


class HpackDecoder:
    """Decodes the header blocks of one connection, in order (they share the dynamic table)."""

    def __init__(self, max_size: int = 4096) -> None:
        self.max_size = max_size  # SETTINGS_HEADER_TABLE_SIZE: this client keeps the default
        self.table_size = max_size
        self.dynamic: list[tuple[str, str]] = []  # newest first

    def _int(self, data: bytes, i: int, prefix_bits: int) -> tuple[int, int]:
        limit = (1 << prefix_bits) - 1
        value = data[i] & limit
        i += 1
        if value < limit:
            return value, i
        shift = 0
        while True:
            byte = data[i]
            i += 1
            value += (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                return value, i
            if shift > 28:
                raise ValueError("HPACK integer too large")

    def _str(self, data: bytes, i: int) -> tuple[str, int]:
        huffman = data[i] & 0x80
        length, i = self._int(data, i, 7)
        raw = data[i : i + length]
        if len(raw) != length:
            raise ValueError("truncated HPACK string")
        return (huffman_decode(raw) if huffman else raw).decode("latin-1"), i + length

    def _entry(self, index: int) -> tuple[str, str]:
        if 1 <= index <= len(STATIC_TABLE):
            return STATIC_TABLE[index - 1]
        j = index - len(STATIC_TABLE) - 1
        if 0 <= j < len(self.dynamic):
            return self.dynamic[j]
        raise ValueError(f"HPACK index {index} out of range")

    def _add(self, name: str, value: str) -> None:
        self.dynamic.insert(0, (name, value))
        self._evict()

    def _evict(self) -> None:
        while self.dynamic and sum(len(n) + len(v) + 32 for n, v in self.dynamic) > self.table_size:
            self.dynamic.pop()

    def decode(self, block: bytes) -> list[tuple[str, str]]:
        """The header fields of one block. Raises ValueError (or IndexError) on a malformed one."""
        fields, i = [], 0
        while i < len(block):
            b = block[i]
            if b & 0x80:  # indexed field
                index, i = self._int(block, i, 7)
                fields.append(self._entry(index))
                continue
            if b & 0xE0 == 0x20:  # dynamic table size update
                size, i = self._int(block, i, 5)
                if size > self.max_size:
                    raise ValueError("HPACK table size above the limit")
                self.table_size = size
                self._evict()
                continue
            indexing = b & 0xC0 == 0x40  # literal with incremental indexing; else without/never
            index, i = self._int(block, i, 6 if indexing else 4)
            if index:
                name = self._entry(index)[0]
            else:
                name, i = self._str(block, i)
            value, i = self._str(block, i)
            fields.append((name, value))
            if indexing:
                self._add(name, value)
        return fields


# ---------------------------------------------------------------------------------------- HTTP/2


def frame(kind: int, flags: int, stream: int, payload: bytes = b"") -> bytes:
    return struct.pack(">I", len(payload))[1:] + bytes([kind, flags]) + struct.pack(">I", stream) + payload


class _Connection:
    """Reads frames from a socket, every read bounded by the one deadline."""

    def __init__(self, sock: socket.socket, deadline: float) -> None:
        self.sock, self.deadline, self.buf = sock, deadline, b""

    def _remaining(self) -> float:
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise NoAnswer
        return left

    def send(self, data: bytes) -> None:
        self.sock.settimeout(self._remaining())
        try:
            self.sock.sendall(data)
        except TimeoutError:
            raise NoAnswer from None
        except OSError:
            raise WrongAnswer("it closed the connection") from None

    def _fill(self, n: int) -> None:
        while len(self.buf) < n:
            self.sock.settimeout(self._remaining())
            try:
                chunk = self.sock.recv(65536)
            except TimeoutError:
                raise NoAnswer from None
            except OSError:  # reset, or a TLS error
                raise WrongAnswer("it closed the connection") from None
            if not chunk:
                raise WrongAnswer("it closed the connection")
            self.buf += chunk

    def first_line(self) -> str:
        """What the peer sent up to its first line end (at most 80 bytes), for a message."""
        try:
            while b"\n" not in self.buf and len(self.buf) < 80:
                self._fill(len(self.buf) + 1)
        except (NoAnswer, WrongAnswer):
            pass
        line = self.buf[:80].split(b"\n")[0].rstrip(b"\r")
        return line.decode("ascii", "backslashreplace")

    def header(self) -> tuple[int, int, int, int]:
        """The next frame's (length, type, flags, stream)."""
        self._fill(9)
        length = int.from_bytes(self.buf[:3], "big")
        kind, flags = self.buf[3], self.buf[4]
        stream = int.from_bytes(self.buf[5:9], "big") & 0x7FFFFFFF
        return length, kind, flags, stream

    def frame(self) -> tuple[int, int, int, bytes]:
        """The next frame: (type, flags, stream, payload)."""
        length, kind, flags, stream = self.header()
        if length > MAX_FRAME:
            raise WrongAnswer(f"it sent an HTTP/2 frame of {length} bytes, above the {MAX_FRAME} allowed")
        self._fill(9 + length)
        payload, self.buf = self.buf[9 : 9 + length], self.buf[9 + length :]
        return kind, flags, stream, payload


def _shown(value: str | None) -> str:
    """A value the peer sent, fit for a one-line message: quoted, escaped, at most 80 characters."""
    return "none" if value is None else repr(value[:80])


def _header_fragment(flags: int, payload: bytes) -> bytes:
    """A HEADERS frame's header block fragment: padding and priority removed."""
    pad = 0
    if flags & PADDED:
        if not payload:
            raise WrongAnswer("it sent a malformed HTTP/2 HEADERS frame")
        pad, payload = payload[0], payload[1:]
    if flags & PRIORITY:
        payload = payload[5:]
    if pad > len(payload):
        raise WrongAnswer("it sent a malformed HTTP/2 HEADERS frame")
    return payload[: len(payload) - pad]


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


def grpc_call(
    host: str, port: int, path: str, timeout_s: float, tls: bool = False, empty_message: bool = False
) -> None:
    """Make the gRPC call ``path`` (e.g. ``/pkg.Service/Method``) with no request message, or
    with one empty (all-default) protobuf message for a unary method (``empty_message``).

    Returns when the server answered it with ``grpc-status 0``, all within timeout_s.

    Raises:
        OSError: nothing accepted the TCP connection.
        NoAnswer: something accepted it but did not answer before the deadline.
        WrongAnswer: something answered, but not as a gRPC server that serves the call.
    """
    deadline = time.monotonic() + timeout_s
    sock = _open(host, port, tls, deadline)
    try:
        conn = _Connection(sock, deadline)
        authority = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        request = b"".join(
            encode_field(n, v)
            for n, v in (
                (":method", "POST"),
                (":scheme", "https" if tls else "http"),
                (":path", path),
                (":authority", authority),
                ("content-type", "application/grpc"),
                ("te", "trailers"),
            )
        )
        if empty_message:  # a length-prefixed message of 0 bytes: uncompressed, length 0
            body = frame(HEADERS, END_HEADERS, STREAM, request) + frame(DATA, END_STREAM, STREAM, bytes(5))
        else:
            body = frame(HEADERS, END_HEADERS | END_STREAM, STREAM, request)
        conn.send(PREFACE + frame(SETTINGS, 0, 0) + body)
        _, kind, flags, stream = conn.header()
        if kind != SETTINGS or flags & ACK or stream != 0:
            raise WrongAnswer(f"it answered {conn.first_line()!r}, not with an HTTP/2 SETTINGS frame")
        conn.frame()
        conn.send(frame(SETTINGS, ACK, 0))
        _await_response(conn, path)
        try:
            conn.send(frame(GOAWAY, 0, 0, struct.pack(">II", 0, 0)))  # NO_ERROR: we are done
        except (NoAnswer, WrongAnswer):
            pass
    finally:
        sock.close()


def _await_response(conn: _Connection, path: str) -> None:
    hpack = HpackDecoder()
    blocks = 0  # header blocks seen on the stream: the response's headers, then its trailers
    while True:
        kind, flags, stream, payload = conn.frame()
        if kind == GOAWAY:
            code = int.from_bytes(payload[4:8], "big") if len(payload) >= 8 else -1
            raise WrongAnswer(f"it refused the call {path} (HTTP/2 GOAWAY, error code {code})")
        if kind == PING and not flags & ACK:
            conn.send(frame(PING, ACK, 0, payload))
        if stream != STREAM:
            continue
        if kind == RST_STREAM:
            code = int.from_bytes(payload[:4], "big") if len(payload) >= 4 else -1
            raise WrongAnswer(f"it reset the call {path} (HTTP/2 RST_STREAM, error code {code})")
        if kind == DATA and flags & END_STREAM:
            raise WrongAnswer(f"the call {path} ended without a gRPC status")
        if kind != HEADERS:
            continue
        block = _header_fragment(flags, payload)
        end_stream = flags & END_STREAM
        while not flags & END_HEADERS:
            kind, flags, stream, payload = conn.frame()
            if (kind, stream) != (CONTINUATION, STREAM):
                raise WrongAnswer("it broke an HTTP/2 header block")
            block += payload
        try:
            fields = dict(hpack.decode(block))
        except (ValueError, IndexError):
            raise WrongAnswer("it sent an undecodable HTTP/2 header block") from None
        blocks += 1
        if blocks == 1:
            status = fields.get(":status")
            if status != "200":
                raise WrongAnswer(f"the call {path} got HTTP :status {_shown(status)}, not 200")
            content_type = fields.get("content-type", "")
            if not content_type.startswith("application/grpc"):
                raise WrongAnswer(f"it answered content-type {_shown(content_type)}, not application/grpc")
        if end_stream:
            code = fields.get("grpc-status")
            if code != "0":
                message = fields.get("grpc-message", "")
                detail = f" ({_shown(message)})" if message else ""
                raise GrpcStatus(f"the call {path} failed with grpc-status {_shown(code)}{detail}", code)
            return
