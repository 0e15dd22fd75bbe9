"""A small real RTSP server on 127.0.0.1 for stream-source tests: JPEG frames over RTP (RFC 2435), TCP-interleaved.

It speaks what FFmpeg's RTSP client needs (OPTIONS, DESCRIBE with an SDP for payload type 26, SETUP, PLAY,
GET_PARAMETER, TEARDOWN); a SETUP asking for UDP gets 461 Unsupported Transport, on which FFmpeg retries over
TCP. After PLAY the given baseline JPEG frames (4:2:0, standard Huffman tables, as ``cv2.imencode`` writes them)
are sent over and over, ``fps`` a second, each split into RTP/JPEG packets with its quantisation tables in-band
(Q = 255), until the client goes away.
"""

from __future__ import annotations

import socket
import socketserver
import struct
import threading
import time
from types import TracebackType

RTP_JPEG = 26
MAX_PAYLOAD = 1400


def parse_jpeg(data: bytes) -> tuple[int, int, list[bytes], bytes]:
    """Baseline JPEG -> (width, height, quantisation tables [64 bytes each, as stored], entropy-coded scan)."""
    assert data[:2] == b"\xff\xd8", "expected a JPEG (SOI)"
    pos, tables, width, height = 2, [], 0, 0
    while pos < len(data):
        marker = data[pos + 1]
        length = struct.unpack(">H", data[pos + 2:pos + 4])[0]
        body = data[pos + 4:pos + 2 + length]
        if marker == 0xDB:  # DQT: one or more 8-bit tables
            k = 0
            while k < len(body):
                assert body[k] >> 4 == 0, "expected 8-bit quantisation tables"
                tables.append(body[k + 1:k + 65])
                k += 65
        elif marker == 0xC0:  # SOF0
            height, width = struct.unpack(">HH", body[1:5])
            assert body[5] == 3 and body[7] == 0x22, "expected YCbCr 4:2:0"
        elif marker == 0xDD:
            raise AssertionError("expected no restart markers")
        elif marker == 0xDA:  # SOS: the scan runs to EOI
            scan = data[pos + 2 + length:]
            if scan.endswith(b"\xff\xd9"):
                scan = scan[:-2]
            return width, height, tables, scan
        pos += 2 + length
    raise AssertionError("expected a scan (SOS)")


def rtp_packets(jpeg: bytes, seq: int, timestamp: int, ssrc: int = 0x6753_4454) -> list[bytes]:
    """One JPEG frame as RTP/JPEG packets (RFC 2435: type 1 = 4:2:0, Q 255 with the tables in the first one)."""
    width, height, tables, scan = parse_jpeg(jpeg)
    assert len(tables) == 2 and width % 8 == 0 and height % 8 == 0 and width <= 2040 and height <= 2040
    qheader = struct.pack(">BBH", 0, 0, 128) + tables[0] + tables[1]
    packets = []
    offset = 0
    while offset < len(scan):
        extra = qheader if offset == 0 else b""
        chunk = scan[offset:offset + MAX_PAYLOAD - len(extra)]
        last = offset + len(chunk) >= len(scan)
        rtp = struct.pack(">BBHII", 0x80, (0x80 if last else 0) | RTP_JPEG, (seq + len(packets)) & 0xFFFF,
                          timestamp & 0xFFFFFFFF, ssrc)
        jpeg_header = struct.pack(">B", 0) + offset.to_bytes(3, "big") + struct.pack(">BBBB", 1, 255, width // 8,
                                                                                     height // 8)
        packets.append(rtp + jpeg_header + extra + chunk)
        offset += len(chunk)
    return packets


class _Handler(socketserver.BaseRequestHandler):
    server: _Server

    def handle(self) -> None:
        conn: socket.socket = self.request
        conn.settimeout(None)
        buffer = b""
        playing = threading.Event()
        sender: threading.Thread | None = None
        try:
            while True:
                while b"\r\n\r\n" not in buffer:
                    data = conn.recv(4096)
                    if not data:
                        return
                    buffer += data
                head, buffer = buffer.split(b"\r\n\r\n", 1)
                lines = head.decode("latin-1").split("\r\n")
                method, url = lines[0].split(" ")[:2]
                headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
                length = int(headers.get("content-length", "0"))
                while len(buffer) < length:
                    buffer += conn.recv(4096)
                buffer = buffer[length:]
                cseq = headers.get("cseq", "0")
                reply = {"CSeq": cseq}
                status, body = "200 OK", b""
                if method == "OPTIONS":
                    reply["Public"] = "OPTIONS, DESCRIBE, SETUP, PLAY, GET_PARAMETER, TEARDOWN"
                elif method == "DESCRIBE":
                    body = (f"v=0\r\no=- 0 0 IN IP4 127.0.0.1\r\ns=gsdt test\r\nc=IN IP4 0.0.0.0\r\nt=0 0\r\n"
                            f"m=video 0 RTP/AVP {RTP_JPEG}\r\na=control:track0\r\n").encode()
                    reply |= {"Content-Type": "application/sdp", "Content-Base": url.rstrip("/") + "/"}
                elif method == "SETUP":
                    if "TCP" not in headers.get("transport", ""):
                        status = "461 Unsupported Transport"
                    else:
                        reply |= {"Transport": "RTP/AVP/TCP;unicast;interleaved=0-1", "Session": "6753"}
                elif method == "PLAY":
                    reply |= {"Session": "6753", "Range": "npt=0.000-"}
                    playing.set()
                elif method == "TEARDOWN":
                    self._send(conn, f"RTSP/1.0 200 OK\r\nCSeq: {cseq}\r\n\r\n".encode())
                    return
                text = f"RTSP/1.0 {status}\r\n" + "".join(f"{k}: {v}\r\n" for k, v in reply.items())
                text += f"Content-Length: {len(body)}\r\n\r\n" if body else "\r\n"
                self._send(conn, text.encode() + body)
                if playing.is_set() and sender is None:
                    sender = threading.Thread(target=self._stream, args=(conn,), daemon=True)
                    sender.start()
        except OSError:
            return

    def _send(self, conn: socket.socket, data: bytes) -> None:
        with self.server.lock_for(conn):
            conn.sendall(data)

    def _stream(self, conn: socket.socket) -> None:
        seq, k = 0, 0
        start = time.monotonic()
        try:
            while not self.server.stopping.is_set():
                packets = rtp_packets(self.server.jpegs[k % len(self.server.jpegs)], seq, k * 90000 // 25)
                for packet in packets:
                    self._send(conn, b"$\x00" + struct.pack(">H", len(packet)) + packet)
                seq += len(packets)
                k += 1
                time.sleep(max(0.0, start + k / self.server.fps - time.monotonic()))
        except OSError:
            return


class _Server(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, jpegs: list[bytes], fps: float) -> None:
        super().__init__(("127.0.0.1", 0), _Handler)
        self.jpegs = jpegs
        self.fps = fps
        self.stopping = threading.Event()
        self._locks: dict[int, threading.Lock] = {}
        self._guard = threading.Lock()

    def lock_for(self, conn: socket.socket) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(id(conn), threading.Lock())


class RtspServer:
    """``with RtspServer(jpegs) as server: server.url`` (``rtsp://127.0.0.1:PORT/live``)."""

    def __init__(self, jpegs: list[bytes], fps: float = 25.0) -> None:
        self._server = _Server(jpegs, fps)
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        host, port = self._server.server_address[:2]
        return f"rtsp://{host}:{port}/live"

    def __enter__(self) -> RtspServer:
        self._thread.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self._server.stopping.set()
        self._server.shutdown()
        self._server.server_close()
