"""A tiny live MJPEG-over-HTTP camera (multipart/x-mixed-replace), for reconnect tests.

Runs in its own process (``python mjpeg_server.py PORT FPS FRAMES``): it serves FRAMES frames at
FPS to each client and then drops the connection, like a camera that goes away. A second client
(the bus reconnecting) gets a fresh stream.
"""

from __future__ import annotations

import io
import sys
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
from PIL import Image

BOUNDARY = "openralframe"


def jpeg(i: int) -> bytes:
    a = np.zeros((120, 160, 3), np.uint8)
    a[:, (i * 7) % 160] = 255
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="JPEG", quality=80)
    return buf.getvalue()


class Handler(BaseHTTPRequestHandler):
    fps = 20.0
    frames = 40

    def do_GET(self) -> None:
        self.send_response(200)
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        self.end_headers()
        try:
            for i in range(self.frames):
                data = jpeg(i)
                self.wfile.write(
                    f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                    f"Content-Length: {len(data)}\r\n\r\n".encode()
                )
                self.wfile.write(data + b"\r\n")
                self.wfile.flush()
                time.sleep(1 / self.fps)
        except (BrokenPipeError, ConnectionResetError):
            pass
        self.close_connection = True

    def log_message(self, *args: object) -> None:
        pass


if __name__ == "__main__":
    port, Handler.fps, Handler.frames = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
    ThreadingHTTPServer(("127.0.0.1", port), Handler).serve_forever()
