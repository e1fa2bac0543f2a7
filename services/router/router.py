"""Zenoh wiring of ``gsm router``: one Zenoh session in router mode that clients connect to.

The config is the one :func:`shared.settings.zenoh_config` builds: ``GSM_ZENOH_CONFIG_FILE`` first (the
router config of ``gsm security init`` for a secured bus, or ``docker/zenohd.json5``), then the listen
endpoints of the settings (``GSM_ZENOH_LISTEN`` or ``--listen``; loopback ``tcp/127.0.0.1:7447`` when
neither names any). The router is also a :class:`~shared.runtime.Service` named ``router``: it holds the
liveliness token ``alive/router/<instance>`` and answers ``service/router/<instance>/health``, so that
``gsm health router`` is its readiness check. SIGTERM / SIGINT close the session; exit status 0.
"""

from __future__ import annotations

from shared.log import setup_logging
from shared.runtime import Service
from shared.settings import CommonSettings


def router_settings(settings: CommonSettings, listen: list[str] | None = None) -> CommonSettings:
    """``settings`` in router mode (no outgoing connections), listening on ``listen`` when given."""
    fields = {**settings.model_dump(), "zenoh_mode": "router", "zenoh_connect": []}
    if listen:
        fields["zenoh_listen"] = list(listen)
    return CommonSettings(**fields)


def main(listen: list[str] | None = None) -> int:
    settings = router_settings(CommonSettings(), listen)
    setup_logging(settings.log_level, settings.log_format, service="router")
    return Service("router", settings).run()
