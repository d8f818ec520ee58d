"""A threaded HTTP server on 127.0.0.1 serving in-memory files, with Range support and fault injection."""

from __future__ import annotations

import contextlib
import http.server
import io
import socket
import threading
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class ServerState:
    """What the server serves and what it was asked; tests edit it between requests."""

    files: dict[str, bytes] = field(default_factory=dict)
    cut_once: dict[str, int] = field(default_factory=dict)  # path -> bytes sent before dropping, once
    ignore_range: bool = False
    requests: list[tuple[str, str | None]] = field(default_factory=list)  # (path, Range header)
    lock: threading.Lock = field(default_factory=threading.Lock)


def _handler(state: ServerState) -> type[http.server.BaseHTTPRequestHandler]:
    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, format: str, *args: object) -> None:  # keep test output quiet
            pass

        def do_GET(self) -> None:  # noqa: N802 - http.server's naming
            range_header = self.headers.get("Range")
            with state.lock:
                state.requests.append((self.path, range_header))
                data = state.files.get(self.path)
                cut = state.cut_once.pop(self.path, None)
            if data is None:
                self.send_error(404, "Not Found")
                return
            start = 0
            if range_header and not state.ignore_range:
                start = int(range_header.removeprefix("bytes=").split("-")[0])
                if start >= len(data):
                    self.send_response(416)
                    self.send_header("Content-Range", f"bytes */{len(data)}")
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                self.send_response(206)
                self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
            else:
                self.send_response(200)
            body = data[start:]
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Accept-Ranges", "bytes")
            self.end_headers()
            if cut is not None:
                self.wfile.write(body[:cut])
                self.wfile.flush()
                self.close_connection = True
                with contextlib.suppress(OSError):
                    self.connection.shutdown(socket.SHUT_RDWR)
                return
            self.wfile.write(body)

    return Handler


@contextlib.contextmanager
def serve(state: ServerState) -> Iterator[str]:
    """Run the server in a thread for the duration of the block; yields its base URL."""
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _handler(state))
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


def closed_port() -> int:
    """A port on 127.0.0.1 that nothing listens on (bound, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


MONO_PARTS = ("rgb/", "rgb.txt", "calibration.txt", "groundtruth.txt")
RGBD_PARTS = ("depth/", "depth.txt", "associated.txt")


def zip_sequence(folder: Path, parts: tuple[str, ...], top: str | None) -> bytes:
    """Zip the given files / folders of a sequence, under a top folder ``top`` (None: flat)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for part in parts:
            path = folder / part.rstrip("/")
            if not path.exists():
                continue
            files = sorted(path.rglob("*")) if path.is_dir() else [path]
            for file in files:
                rel = file.relative_to(folder).as_posix()
                archive.write(file, f"{top}/{rel}" if top else rel)
    return buffer.getvalue()


def publish_sequence(state: ServerState, folder: Path, name: str, flat: bool = False) -> None:
    """Serve ``folder`` as ETH3D archives ``/datasets/<name>_mono.zip`` and ``_rgbd.zip``."""
    top = None if flat else name
    state.files[f"/datasets/{name}_mono.zip"] = zip_sequence(folder, MONO_PARTS, top)
    state.files[f"/datasets/{name}_rgbd.zip"] = zip_sequence(folder, RGBD_PARTS, top)
