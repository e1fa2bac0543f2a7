"""A node built on shared.runtime for the runtime's own process tests (not a product service).

It handles RGB-D frames slowly (``HARNESS_DELAY_S`` each), answers map-info queries with the number
of frames handled, and writes its state file atomically when it stops. Faults on demand: map ``missing``
(typed error), ``crash`` (an exception), ``exit`` (``SystemExit``), ``wrongtype`` (a reply that is not a
message); frame seq 999 (``SystemExit`` in the subscription).
"""

import json
import os
import sys
import threading
import time
from pathlib import Path

from shared import keys
from shared.fsutil import atomic_write_json
from shared.log import setup_logging
from shared.messages import MapInfo, MapRequest, RgbdFrame
from shared.runtime import Service, ServiceError
from shared.settings import CommonSettings


def main() -> int:
    settings = CommonSettings()
    setup_logging(settings.log_level, settings.log_format, service="harness")
    state_path = Path(os.environ["HARNESS_STATE"])
    delay = float(os.environ.get("HARNESS_DELAY_S", "0"))
    handled: list[int] = []
    lock = threading.Lock()
    svc = Service("harness", settings)
    svc.open()

    def on_frame(f: RgbdFrame) -> None:
        if f.seq == 999:
            sys.exit("frame 999 ends the worker")  # a worker that dies anyway: supervised, restarted
        time.sleep(delay)
        with lock:
            handled.append(f.seq)

    def on_info(req: MapRequest, ctx) -> MapInfo:
        if req.map_id == "missing":
            raise ServiceError("not_found", "no map named missing")
        if req.map_id == "crash":
            raise RuntimeError("boom")
        if req.map_id == "exit":
            sys.exit(3)
        if req.map_id == "wrongtype":
            return {"n_keyframes": 1}  # a handler bug: not a message
        with lock:
            return MapInfo(map_id=req.map_id, n_keyframes=len(handled))

    def flush() -> None:
        with lock:
            atomic_write_json(state_path, {"handled": handled, "counters": svc.counters.snapshot()})

    svc.subscribe(keys.key("robot.rgbd", robot_id="*"), RgbdFrame, on_frame, queue_size=64)
    svc.queryable(keys.key("map.info", map_id="*"), MapRequest, on_info)
    svc.on_stop(flush)
    print("READY", flush=True)
    return svc.run()


if __name__ == "__main__":
    sys.exit(main())
