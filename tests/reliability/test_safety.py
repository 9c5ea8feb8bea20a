"""Safety (issue 7): weights load with ``weights_only=True``, no request names a file, the limits are documented,
the container runs as non-root."""

from __future__ import annotations

import ast
import pathlib
import re
from pathlib import Path

import pytest
import torch

from model.errors import CheckpointError
from model.facade import LightingModel
from tests.reliability.conftest import assert_clean_200, assert_json_error, encode, photo

ROOT = Path(__file__).resolve().parents[2]
SOURCE_DIRS = ("model", "service", "scripts")
REQUEST_FIELDS = {
    "/v1/estimate": {"image", "pixels", "outputs", "encoding", "quality", "fit", "top_k"},
    "/v1/render": {"sky_code", "sun_code", "sun", "datetime", "latitude", "longitude", "heading_deg", "local_codes",
                   "sun_visible", "sun_weight", "sun_irradiance", "outputs", "encoding", "quality"},
}
"""Every field a request can carry. None names a file; a new one must be checked for that before it is added here."""


class Payload:
    """Unpickling calls ``Path.touch(marker)``: proof that the pickle ran code."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return pathlib.Path.touch, (self.marker,)


# ------------------------------------------------------------------------------------------------ weights
@pytest.fixture
def malicious_checkpoint(tmp_path, tiny_model) -> tuple[Path, Path]:
    """A checkpoint-shaped file (right format and networks) that also holds a code-running pickle."""
    from model.checkpoint import FORMAT, FORMAT_VERSION

    marker = tmp_path / "pwned"
    obj = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": {}, "state_dicts": tiny_model.state_dicts(),
           "meta": {"name": Payload(marker)}}
    path = tmp_path / "evil.pt"
    torch.save(obj, path)
    return path, marker


def test_pickle_payload_is_live(malicious_checkpoint):
    """Control: without weights_only the file does run its payload (so the next test proves something)."""
    path, marker = malicious_checkpoint
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_weights_load_refuses_code(malicious_checkpoint):
    path, marker = malicious_checkpoint
    with pytest.raises(CheckpointError, match="evil.pt: not a readable urbanlight checkpoint"):
        LightingModel.load(path)
    assert not marker.exists()


def torch_load_calls(path: Path):
    """(line, has weights_only=True) of every torch.load(...) call in a Python file."""
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "load" \
                and isinstance(node.func.value, ast.Name) and node.func.value.id == "torch":
            safe = any(k.arg == "weights_only" and isinstance(k.value, ast.Constant) and k.value.value is True
                       for k in node.keywords)
            yield node.lineno, safe


def test_every_torch_load_is_weights_only():
    unsafe = [f"{p.relative_to(ROOT)}:{line}" for d in SOURCE_DIRS for p in sorted((ROOT / d).rglob("*.py"))
              for line, safe in torch_load_calls(p) if not safe]
    assert not unsafe, f"torch.load without weights_only=True: {unsafe}"


# ------------------------------------------------------------------------------------------------ no file paths
def request_fields(spec: dict, path: str) -> set[str]:
    """Names of the body fields and parameters of POST ``path`` in the OpenAPI document."""
    op = spec["paths"][path]["post"]
    ref = next(iter(op["requestBody"]["content"].values()))["schema"]["$ref"]
    body = spec["components"]["schemas"][ref.rsplit("/", 1)[1]]
    return set(body["properties"]) | {p["name"] for p in op.get("parameters", []) if p["in"] != "header"}


@pytest.mark.parametrize("path", sorted(REQUEST_FIELDS))
def test_request_fields_are_known(client, path):
    assert request_fields(client.get("/openapi.json").json(), path) == REQUEST_FIELDS[path]


@pytest.mark.parametrize("value_of", [lambda ck: str(ck), lambda ck: f"file://{ck}", lambda ck: "preset:tiny",
                                      lambda ck: "../" * 6 + "etc/passwd"], ids=["path", "url", "preset", "traversal"])
def test_quality_cannot_name_a_model_file(client, post, render, checkpoint, value_of):
    """A quality mode is a name the server offers, never a path or a preset to load on request."""
    before = dict(client.app.state.engine.models)
    value = value_of(checkpoint)
    assert_json_error(post(quality=value), 422, "quality")
    assert_json_error(render(quality=value), 422, "quality")
    assert client.app.state.engine.models == before


def test_upload_file_name_is_ignored(client, tmp_path):
    """The multipart file name is never used: only the bytes count (the cache hits), nothing is written."""
    data = encode(photo(40, 31))
    answers = [client.post("/v1/estimate", files={"image": (name, data, "image/png")}).json()["image"]
               for name in ("photo.png", "../../../../tmp/evil.png", str(tmp_path / "x.png"))]
    assert [a.pop("feature_cache") for a in answers] == ["miss", "hit", "hit"]
    assert answers[0] == answers[1] == answers[2]
    assert not (tmp_path / "x.png").exists()


# ------------------------------------------------------------------------------------------------ limits
def test_limits_in_openapi(client, settings):
    spec = client.get("/openapi.json").json()
    text = spec["info"]["description"]
    for n in (settings.max_body_bytes, settings.max_image_pixels, settings.max_pixels_per_request,
              settings.queue_size, settings.max_response_bytes, settings.max_header_bytes):
        assert str(n) in text
    for v in (settings.max_aspect_ratio, settings.header_timeout_s, settings.body_timeout_s,
              settings.keep_alive_timeout_s, settings.send_timeout_s):
        assert f"{v:g}" in text
    props = spec["components"]["schemas"]["Body_estimate_v1_estimate_post"]["properties"]
    assert "max_image_pixels" in props["image"]["description"]
    assert "max_pixels_per_request" in props["pixels"]["description"]
    assert {"400", "413", "422", "503"} <= set(spec["paths"]["/v1/estimate"]["post"]["responses"])


def test_limits_in_model_card(client, settings):
    lim = assert_clean_200(client.get("/v1/model"))["limits"]
    assert lim == {k: getattr(settings, k) for k in lim}
    assert {"max_body_bytes", "max_image_pixels", "max_pixels_per_request", "max_aspect_ratio", "max_response_bytes",
            "header_timeout_s", "body_timeout_s", "keep_alive_timeout_s", "max_header_bytes"} <= set(lim)


def test_limits_in_readme():
    from service.settings import Settings

    text = (ROOT / "service" / "README.md").read_text()
    defaults = Settings()
    for name in ("max_body_bytes", "max_image_pixels", "max_pixels_per_request", "queue_size", "queue_timeout_s",
                 "cache_size", "max_aspect_ratio", "max_response_bytes", "header_timeout_s", "max_header_bytes",
                 "body_timeout_s", "keep_alive_timeout_s", "send_timeout_s"):
        assert f"`{name}`" in text, name
    assert f"| {defaults.max_pixels_per_request} |" in text
    assert f"| {defaults.max_concurrency} / {defaults.queue_size} / {defaults.queue_timeout_s:g} s |" in text


# ------------------------------------------------------------------------------------------------ container
def final_stage_users(dockerfile: str) -> list[str]:
    """The USER values of the Dockerfile's last stage (after its last FROM), in order."""
    lines = [ln.strip() for ln in dockerfile.replace("\\\n", " ").splitlines()]
    last_from = max(i for i, ln in enumerate(lines) if re.match(r"(?i)^FROM\s", ln))
    return [ln.split(None, 1)[1].strip() for ln in lines[last_from:] if re.match(r"(?i)^USER\s", ln)]


def test_container_runs_as_non_root():
    users = final_stage_users((ROOT / "Dockerfile").read_text())
    assert users, "the final stage sets no USER: the container would run as root"
    user, _, group = users[-1].partition(":")
    assert user not in ("0", "root") and group not in ("0", "root"), users[-1]


@pytest.mark.parametrize("text, users", [
    ("FROM a\nUSER 10001\nFROM b\nRUN x\n", []),
    ("FROM a AS x\nFROM b\nUSER root\nRUN y\nUSER 10001:10001\n", ["root", "10001:10001"]),
])
def test_final_stage_users_parser(text, users):
    assert final_stage_users(text) == users
