"""Blocks in one openral call until Ctrl-C: the test sends SIGINT and times the way out.

    interrupt_helper.py start URL     CameraBus.start() on a source that never sends a frame
    interrupt_helper.py pull          Branch.pull(timeout=60) on an appsrc bus fed nothing
    interrupt_helper.py latest        policy.latest(timeout=60) on the same

Prints BLOCKING, then on KeyboardInterrupt prints INTERRUPTED and exits 0.
"""

from __future__ import annotations

import signal
import sys

from openral.bus import BranchSpec, CameraBus, Source

# A job started in the background inherits SIGINT ignored: take the default handler back.
signal.signal(signal.SIGINT, signal.default_int_handler)

what = sys.argv[1]
try:
    if what == "start":
        bus = CameraBus(Source.uri(sys.argv[2]), start_timeout=60)
        print("BLOCKING", flush=True)
        bus.start()
    else:
        with CameraBus(Source.appsrc(64, 48, 30, "RGB")) as bus:
            branch = bus.attach(BranchSpec(name="b", format="RGB"))
            print("BLOCKING", flush=True)
            if what == "pull":
                branch.pull(timeout=60)
            else:
                bus.policy.latest(timeout=60)
    print("RETURNED", flush=True)
except KeyboardInterrupt:
    print("INTERRUPTED", flush=True)
