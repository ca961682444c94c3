"""A real S3-compatible server on 127.0.0.1 for tests (moto's standalone server), and a fault proxy.

``MotoServer``: ``python -m moto.server`` in a subprocess on a free port,
stopped by its own PID.  ``FaultProxy``: a small HTTP proxy in a thread in
front of it that forwards every request unchanged, logs each one (method,
path, Range header, status, body bytes sent, and the body of PUTs), and can
inject the faults object storage really has: refuse a request once (HTTP 503
SlowDown, which S3 sends when it throttles), or cut a response body half-way
(the connection drops mid-object).
"""
from __future__ import annotations

import http.client
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from processes import free_port


def _die_with_parent() -> None:
    """In the server's child process: end it when the test process ends, however that ends (Linux)."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG


class MotoServer:
    """``python -m moto.server -H 127.0.0.1 -p PORT``; ``url`` once up; ``stop()`` ends it by its PID."""

    def __init__(self):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(self.port)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, preexec_fn=_die_with_parent)
        deadline = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(self.url, timeout=1).close()
                return
            except Exception:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"moto server died: {self.proc.stderr.read().decode()[-2000:]}")
                if time.monotonic() > deadline:
                    self.stop()
                    raise RuntimeError("moto server did not come up in 60 s")
                time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@dataclass
class Request:
    method: str
    path: str
    range: str | None
    status: int = 0
    sent: int = 0  # response body bytes sent so far
    body: bytes = b""  # request body (PUT)
    client_left: bool = False  # the client closed the connection before the body was all sent


@dataclass
class Faults:
    """Faults to inject, each once per matching path fragment (a fragment is removed when it fires)."""

    refuse: set[str] = field(default_factory=set)  # GET whose path contains it: 503 SlowDown
    cut: set[str] = field(default_factory=set)  # GET whose path contains it: half the body, then drop


class FaultProxy:
    """HTTP proxy on 127.0.0.1 in front of ``upstream``; ``url``, ``log`` (list of Request), ``faults``."""

    def __init__(self, upstream: str):
        host, port = upstream.replace("http://", "").split(":")
        self.upstream = (host, int(port))
        self.log: list[Request] = []
        self.faults = Faults()
        self.lock = threading.Lock()
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *a):  # quiet
                pass

            def _body(self) -> bytes:
                if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
                    out = b""
                    while True:
                        size = int(self.rfile.readline().split(b";")[0].strip(), 16)
                        if size == 0:
                            while self.rfile.readline() not in (b"\r\n", b"\n", b""):
                                pass
                            return out
                        out += self.rfile.read(size)
                        self.rfile.readline()
                n = int(self.headers.get("Content-Length") or 0)
                return self.rfile.read(n) if n else b""

            def _fault(self, kind: str) -> bool:
                with proxy.lock:
                    for frag in list(getattr(proxy.faults, kind)):
                        if frag in self.path:
                            getattr(proxy.faults, kind).discard(frag)
                            return True
                return False

            def _handle(self):
                body = self._body()
                req = Request(self.command, self.path, self.headers.get("Range"), body=body if self.command == "PUT"
                              else b"")
                with proxy.lock:
                    proxy.log.append(req)
                if self.command == "GET" and self._fault("refuse"):
                    msg = b"<?xml version='1.0'?><Error><Code>SlowDown</Code><Message>Reduce your request rate.</Message></Error>"
                    req.status = 503
                    self.send_response(503)
                    self.send_header("Content-Type", "application/xml")
                    self.send_header("Content-Length", str(len(msg)))
                    self.end_headers()
                    self.wfile.write(msg)
                    return
                cut = self.command == "GET" and self._fault("cut")
                conn = http.client.HTTPConnection(*proxy.upstream, timeout=60)
                headers = {k: v for k, v in self.headers.items() if k.lower() not in ("transfer-encoding",
                                                                                      "connection")}
                if body or self.command in ("PUT", "POST"):
                    headers["Content-Length"] = str(len(body))
                conn.request(self.command, self.path, body=body or None, headers=headers)
                resp = conn.getresponse()
                req.status = resp.status
                data_len = resp.getheader("Content-Length")
                self.send_response(resp.status)
                for k, v in resp.getheaders():
                    if k.lower() not in ("transfer-encoding", "connection", "date", "server"):
                        self.send_header(k, v)
                if data_len is None and self.command != "HEAD":
                    payload = resp.read()
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                    req.sent = len(payload)
                    conn.close()
                    return
                self.end_headers()
                if self.command == "HEAD":
                    conn.close()
                    return
                total = int(data_len)
                limit = total // 2 if cut else total
                try:
                    while req.sent < limit:
                        chunk = resp.read(min(64 * 1024, limit - req.sent))
                        if not chunk:
                            break
                        self.wfile.write(chunk)
                        self.wfile.flush()
                        req.sent += len(chunk)
                except ConnectionError:  # a reader that stops early hangs up mid-body (no proxy fault)
                    req.client_left = True
                    self.close_connection = True
                    return
                finally:
                    conn.close()
                if cut:  # drop the connection mid-body, as a reset network would
                    self.close_connection = True
                    self.connection.shutdown(socket.SHUT_RDWR)

            do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = _handle

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True, name="fault-proxy")
        self.thread.start()

    def requests(self, method: str | None = None, fragment: str = "") -> list[Request]:
        with self.lock:
            return [r for r in self.log if (method is None or r.method == method) and fragment in r.path]

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
