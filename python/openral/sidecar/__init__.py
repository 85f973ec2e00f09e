"""The VLM sidecar: a grounding model in its own process and venv, reached over ZMQ + msgpack.

- :mod:`.grounding`: grounding text → detections (pure; the client's side).
- :mod:`.protocol`: the versioned, size-bounded msgpack messages both sides speak.
- :mod:`.server`: the ZMQ REP server that loads the model (runs in the sidecar venv).
- :mod:`.provision`: creating the sidecar venv and the command that starts the server.
- :mod:`.client`: the client's connection and the supervision of a server it starts.
- ``requirements.in`` / ``requirements.lock``: the sidecar venv's requirements, and the
  hash-locked tree resolved from them that provisioning installs (``--require-hashes``).
- :mod:`.cli`: the ``openral sidecar provision | serve`` commands.

The detector is :class:`openral.detectors.locateanything.LocateAnythingDetector`. This package
imports nothing at import time: the server imports it in a venv that has only the standard
library, pyzmq, msgpack and the model's stack.
"""

from __future__ import annotations

__all__: list[str] = []
