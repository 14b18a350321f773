"""A TCP server a client cannot exhaust: a thread per connection, at most ``max_connections``
at once, and a ``close`` that ends every connection within a bound.

The twin's OpenIGTLink server and the segmentation service build on it. A connection over the
limit is answered with the server's ``refusal`` bytes (the protocol's own error message) and
closed on the accept thread, so no thread is made for it. Idle timeouts are the handlers'
(each protocol knows what idle means).
"""

from __future__ import annotations

import socket
import socketserver
import threading
import time

__all__ = ["LimitedTCPServer"]


def _send_nowait(sock: socket.socket, data: bytes) -> None:
    """Best effort: what fits in the socket's buffer now, never a wait."""
    if not data:
        return
    try:
        sock.setblocking(False)
        sock.send(data)
    except OSError:
        pass


class LimitedTCPServer(socketserver.ThreadingTCPServer):
    """``ThreadingTCPServer`` with a connection limit, a peer filter and a bounded close.

    Parameters
    ----------
    address, handler : as ``socketserver.TCPServer``.
    max_connections : connections served at once; more are refused (``refused`` counts them).
    refusal : ``refusal(reason) -> bytes`` sent to a refused peer before it is closed.
    allow_peer : ``allow_peer(host) -> bool``; a peer it refuses is closed unanswered.
    """

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 128  # a burst of connects waits in the backlog, not in SYN retries

    def __init__(self, address, handler, *, max_connections: int, refusal=None, allow_peer=None):
        if max_connections < 1:
            raise ValueError(f"max_connections: expected >= 1, got {max_connections}")
        super().__init__(address, handler)
        self.max_connections = int(max_connections)
        self.refusal = refusal
        self.allow_peer = allow_peer
        self.refused = 0
        self._conns: set[socket.socket] = set()
        self._conns_lock = threading.Lock()
        self._thread: threading.Thread | None = None

    @property
    def connections(self) -> int:
        """Connections being served now."""
        with self._conns_lock:
            return len(self._conns)

    def verify_request(self, request, client_address) -> bool:
        if self.allow_peer is not None and not self.allow_peer(client_address[0]):
            return False
        with self._conns_lock:
            if len(self._conns) < self.max_connections:
                self._conns.add(request)
                return True
            self.refused += 1
        if self.refusal is not None:
            _send_nowait(
                request,
                self.refusal(f"connection limit of {self.max_connections} reached; try later"),
            )
        return False

    def shutdown_request(self, request) -> None:
        with self._conns_lock:
            self._conns.discard(request)
        super().shutdown_request(request)

    def start(self, name: str) -> LimitedTCPServer:
        """Serve on a daemon thread named ``name``."""
        if self._thread is None:
            self._thread = threading.Thread(
                target=self.serve_forever, kwargs={"poll_interval": 0.1}, name=name, daemon=True
            )
            self._thread.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop accepting, close the port, shut every connection down and wait up to
        ``timeout_s`` for their threads (the handlers see end of stream and return)."""
        if self._thread is not None:
            self.shutdown()
            self._thread.join(timeout=timeout_s)
            self._thread = None
        self.server_close()
        with self._conns_lock:
            conns = list(self._conns)
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        deadline = time.monotonic() + timeout_s
        while self.connections and time.monotonic() < deadline:
            time.sleep(0.01)
