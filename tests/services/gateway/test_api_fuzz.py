"""Property-based run of the gateway from its committed OpenAPI document: no 5xx on any input."""

import json

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

from services.gateway.app import create_app
from services.gateway.config import GatewaySettings
from services.schemas import ROOT


def operations():
    return json.loads((ROOT / "openapi.json").read_text())


def test_no_server_errors_on_generated_requests(bus, tmp_path, api_key):
    app = create_app(GatewaySettings(api_keys=[api_key], max_image_bytes=200_000), bus, tmp_path)
    schema = schemathesis.openapi.from_dict(operations())
    schema.app = app  # calls go to the ASGI app in-process
    seen = []
    for result in schema.get_all_operations():
        op = result.ok()
        seen.append(op.label)

        @given(op.as_strategy())
        @settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def run(case):
            for headers in ({"X-API-Key": api_key}, {}):
                response = case.call(headers=headers)
                assert response.status_code < 500, (op.label, response.status_code, response.text)
                if response.status_code >= 400 and op.path != "/readyz":
                    assert "error" in response.json(), (op.label, response.text)

        run()
    assert len(seen) == 11
    assert len(bus.calls) > 20  # generated requests reached the bus, not just the validators
