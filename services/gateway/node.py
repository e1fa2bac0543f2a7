"""The gateway process: the FastAPI app under uvicorn, on the bus as service ``gateway``."""

from __future__ import annotations

import contextlib
import signal
import sys

import uvicorn

from services.gateway.app import create_app
from services.gateway.bus import ZenohBus
from services.gateway.config import GatewaySettings
from shared.log import setup_logging
from shared.runtime import Service
from shared.settings import CommonSettings


class _Server(uvicorn.Server):
    """uvicorn re-raises SIGTERM after its graceful shutdown (exit -15); we close the bus and exit 0."""

    @contextlib.contextmanager
    def capture_signals(self):
        old = {s: signal.signal(s, lambda *_: self.handle_exit(s, None)) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            yield
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)


def main() -> int:
    common, settings = CommonSettings(), GatewaySettings()
    setup_logging(common.log_level, common.log_format, service="gateway")
    svc = Service("gateway", common).open()
    app = create_app(settings, ZenohBus(svc), common.data_dir)
    svc.ready()
    # uvicorn owns SIGTERM / SIGINT here: it drains open requests, then we close the bus session.
    server = _Server(uvicorn.Config(app, host=settings.host, port=settings.port, log_config=None,
                                           access_log=False, timeout_graceful_shutdown=int(common.shutdown_grace_s)))
    server.run()
    svc.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
