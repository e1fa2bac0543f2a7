"""The gateway process: the FastAPI app under uvicorn, on the bus as service ``gateway``."""

from __future__ import annotations

import sys

import uvicorn

from services.gateway.app import create_app
from services.gateway.bus import ZenohBus
from services.gateway.config import GatewaySettings
from shared.log import setup_logging
from shared.runtime import Service
from shared.settings import CommonSettings


def main() -> int:
    common, settings = CommonSettings(), GatewaySettings()
    setup_logging(common.log_level, common.log_format, service="gateway")
    svc = Service("gateway", common).open()
    app = create_app(settings, ZenohBus(svc), common.data_dir)
    svc.ready()
    # uvicorn owns SIGTERM / SIGINT here: it drains open requests, then we close the bus session.
    server = uvicorn.Server(uvicorn.Config(app, host=settings.host, port=settings.port, log_config=None,
                                           access_log=False, timeout_graceful_shutdown=int(common.shutdown_grace_s)))
    server.run()
    svc.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
