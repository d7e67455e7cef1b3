"""The OpenAPI document: valid, every $ref resolvable, short stable operationIds, and a
client generated from it by openapi-python-client that drives a real server."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from calib_client import Client
from openapi_spec_validator import validate

from tests.clients.conftest import plate_measurement
from tests.conftest import ADMIN_SECRET
from tests.service.servers import Server

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("clients")]

#: (method, path) → operationId. Pinned: generated clients name their functions by them.
OPERATIONS = {
    ("get", "/healthz"): "healthz",
    ("get", "/readyz"): "readyz",
    ("get", "/metrics"): "metrics",
    ("get", "/v1/keys"): "list_keys",
    ("post", "/v1/keys"): "create_key",
    ("delete", "/v1/keys/{key_id}"): "revoke_key",
    ("post", "/v1/devices"): "create_device",
    ("get", "/v1/devices"): "list_devices",
    ("get", "/v1/devices/{device_id}"): "get_device",
    ("patch", "/v1/devices/{device_id}"): "update_device",
    ("get", "/v1/devices/{device_id}/audit"): "device_audit",
    ("post", "/v1/devices/{device_id}/grids"): "upload_grid",
    ("get", "/v1/devices/{device_id}/grids"): "list_grids",
    ("get", "/v1/devices/{device_id}/grids/{grid_id}"): "get_grid",
    ("post", "/v1/devices/{device_id}/calibrations"): "create_calibration",
    ("get", "/v1/devices/{device_id}/calibrations"): "list_calibrations",
    ("get", "/v1/devices/{device_id}/calibrations/{version}"): "get_calibration",
    ("get", "/v1/devices/{device_id}/calibrations/{version}/model"): "get_model",
    ("get", "/v1/devices/{device_id}/calibrations/{version}/plots/{filename}"): "get_plot",
    ("get", "/v1/devices/{device_id}/calibrations/{version}/certificate.pdf"): "get_certificate",
    ("post", "/v1/devices/{device_id}/calibrations/{version}/activate"): "activate_calibration",
    ("get", "/v1/devices/{device_id}/drift"): "get_drift",
    ("post", "/v1/devices/{device_id}/selection"): "post_selection",
    ("post", "/v1/devices/{device_id}/transform/forward"): "transform_forward",
    ("post", "/v1/devices/{device_id}/transform/inverse"): "transform_inverse",
}
#: The generator has no model for these bodies; it is told to treat them as bytes.
GENERATOR_CONFIG = """content_type_overrides:
  application/x-npy: application/octet-stream
  text/csv: application/octet-stream
"""


@pytest.fixture(scope="module")
def document(server: Server) -> dict[str, Any]:
    r = httpx.get(f"{server.url}/openapi.json")
    assert r.status_code == 200
    doc: dict[str, Any] = r.json()
    return doc


def operations(doc: dict[str, Any]) -> dict[tuple[str, str], str]:
    return {
        (method, path): op["operationId"]
        for path, item in doc["paths"].items()
        for method, op in item.items()
        if method in {"get", "post", "put", "patch", "delete"}
    }


def refs(node: Any) -> Iterator[str]:
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "$ref" and isinstance(value, str):
                yield value
            else:
                yield from refs(value)
    elif isinstance(node, list):
        for item in node:
            yield from refs(item)


def resolve(doc: dict[str, Any], ref: str) -> Any:
    assert ref.startswith("#/"), f"external or relative $ref {ref!r}"
    node: Any = doc
    for part in ref[2:].split("/"):
        part = part.replace("~1", "/").replace("~0", "~")
        assert isinstance(node, dict) and part in node, f"dangling $ref {ref!r}"
        node = node[part]
    return node


def test_the_document_is_valid_and_every_ref_resolves(document: dict[str, Any]) -> None:
    validate(document)  # OpenAPI 3.1 structure, unique operationIds
    found = set(refs(document))
    assert "#/components/schemas/PlateIn" in found  # the grid upload's plate, now hoisted
    for ref in found:
        resolve(document, ref)
    assert "$defs" not in json.dumps(document)


def test_operation_ids_are_short_and_stable(document: dict[str, Any]) -> None:
    assert operations(document) == OPERATIONS


def generate(document: dict[str, Any], tmp_path: Path) -> tuple[Any, str]:
    spec = tmp_path / "openapi.json"
    spec.write_text(json.dumps(document))
    config = tmp_path / "generator.yaml"
    config.write_text(GENERATOR_CONFIG)
    bindir = str(Path(sys.executable).parent)  # openapi-python-client and ruff live here
    env = {**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}"}
    out = subprocess.run(
        [
            os.path.join(bindir, "openapi-python-client"),
            "generate",
            "--path",
            str(spec),
            "--config",
            str(config),
            "--meta",
            "none",
            "--output-path",
            str(tmp_path / "generated_calib"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    log = out.stdout + out.stderr
    assert out.returncode == 0, log
    sys.path.insert(0, str(tmp_path))
    return importlib.import_module("generated_calib"), log


def test_a_generated_client_covers_every_operation_and_drives_the_server(
    server: Server, document: dict[str, Any], tmp_path: Path
) -> None:
    _, log = generate(document, tmp_path)
    try:
        assert "Warning" not in log and "WARNING" not in log, log
        generated = {
            p.stem
            for p in (tmp_path / "generated_calib" / "api").glob("*/*.py")
            if p.stem != "__init__"
        }
        assert generated == set(OPERATIONS.values())
        client_mod = importlib.import_module("generated_calib.client")

        def api(name: str) -> Any:
            (module,) = (tmp_path / "generated_calib" / "api").glob(f"*/{name}.py")
            return importlib.import_module(f"generated_calib.api.{module.parent.name}.{name}")

        models = importlib.import_module("generated_calib.models")
        admin = client_mod.AuthenticatedClient(base_url=server.url, token=ADMIN_SECRET)

        created = api("create_device").sync_detailed(
            client=admin,
            body=models.DeviceCreate.from_dict(
                {"id": "generated-1", "name": "generated", "unit": "counts", "profile": {}}
            ),
        )
        assert created.status_code == 201, created.content
        plate, samples = plate_measurement()
        measured = np.where(np.isnan(samples), None, samples).tolist()
        measured = [
            [[None if None in node else node for node in row] for row in rep] for rep in measured
        ]
        upload = api("upload_grid").sync_detailed(
            "generated-1",
            client=admin,
            body=models.UploadGridJsonGridUpload.from_dict({"plate": plate, "measured": measured}),
            idempotency_key="generated-upload-1",
        )
        assert upload.status_code == 201, upload.content
        assert json.loads(upload.content)["calibration"]["version"] == 1

        uv = samples[0, 2:5, 3:6].reshape(-1, 2)
        batch = api("transform_forward").sync_detailed(
            "generated-1",
            client=admin,
            body=models.TransformForwardJsonBodyType1.from_dict({"points": uv.tolist()}),
        )
        assert batch.status_code == 200, batch.content
        one = api("transform_forward").sync_detailed(
            "generated-1",
            client=admin,
            body=models.TransformForwardJsonBodyType0.from_dict({"u": uv[0, 0], "v": uv[0, 1]}),
        )
        assert one.status_code == 200, one.content
        with Client(server.url, key=ADMIN_SECRET) as reference:
            expected = reference.forward("generated-1", uv)
        got = np.array(json.loads(batch.content)["points"])
        assert np.abs(got - expected.points).max() <= 1e-9
        single = json.loads(one.content)
        assert abs(single["x"] - expected.points[0, 0]) <= 1e-9
        assert abs(single["y"] - expected.points[0, 1]) <= 1e-9
        missing = api("get_device").sync_detailed("no-such-device", client=admin)
        assert missing.status_code == 404
        assert missing.parsed.detail == "device 'no-such-device' does not exist"
    finally:
        sys.path.remove(str(tmp_path))
        for name in [m for m in sys.modules if m.split(".")[0] == "generated_calib"]:
            del sys.modules[name]
