"""Publishes ObjectsMetadata through openral's bridge until Ctrl-C, then stops it the way
``openral run --ros`` does (in ``finally``) and prints how many it published.

    publish_until_interrupted.py [HZ]

It waits for a subscriber before publishing and prints ``PUBLISHING`` when it starts.
"""

from __future__ import annotations

import faulthandler
import signal
import sys
import time

from openral.ros import RosBridge
from openral.schemas import BBox, ObjectDetection2D, ObjectsMetadata


def main() -> int:
    hz = float(sys.argv[1]) if len(sys.argv) > 1 else 50.0
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # the test dumps stacks on a hang
    # A shell that starts a job in the background starts it with SIGINT ignored, and Python then
    # installs no KeyboardInterrupt handler: this program is about Ctrl-C, so it takes it back.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    bridge = RosBridge(None).start()
    try:
        while bridge.stats().objects_subscribers < 1:
            time.sleep(0.01)
        print("PUBLISHING", flush=True)
        det = ObjectDetection2D(
            label="cup", class_id=41, confidence=0.9, bbox=BBox(x=1, y=2, width=3, height=4)
        )
        while True:
            bridge(
                ObjectsMetadata(
                    stamp_ns=time.time_ns(),
                    frame_id="cam0",
                    sensor_id="cam0",
                    model_id="ctrl-c",
                    detections=[det],
                )
            )
            time.sleep(1.0 / hz)
    except KeyboardInterrupt:
        pass
    finally:
        bridge.stop()
    print(f"PUBLISHED {bridge.stats().objects_published}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
