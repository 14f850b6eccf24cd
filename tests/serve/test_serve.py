"""``conla serve``: a real Ray Serve app on the session's local cluster, answering real HTTP requests.

One app is started for the module (a tiny random stage-3 export, an API key, batches of up to 4) and
shut down at its end, so other tests find no Serve running. The served actions must equal the
in-process policy's, to the bit of a bin, alone and in batches of concurrent requests.
"""

from __future__ import annotations

import base64
import io
import os
import socket
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import psutil
import pytest
import requests
import yaml
from PIL import Image

from conla.config import ConfigError, build, dump_yaml
from conla.serve import (
    ActionRequestError,
    ServeConfig,
    check_serve,
    encode_image,
    request_action,
    serve_policy,
)
from conla.serve.application import config_from_args
from conla.serve.checks import check_port_free
from conla.serve.config import API_KEY_ENV
from conla.serve.loadtest import load_test

REPO = Path(__file__).resolve().parents[2]
MAX_BYTES = 256 * 1024  # small, so the over-the-limit bodies are cheap to send
INSTRUCTION = "put the spoon in the pot"
KEY = "test-key-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {KEY}"}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def make_export(folder: Path, action_head: bool) -> Path:
    import torch

    from conla.models.actions import ActionBins
    from conla.models.policy import ConLAPolicy

    torch.manual_seed(0)
    policy = ConLAPolicy.build("debug")
    if action_head:
        acts = np.random.default_rng(0).normal(size=(200, 7))
        acts[:, 6] = acts[:, 6] > 0
        policy.set_action_head(ActionBins.fit(acts))
    return policy.save_pretrained(folder)


def scene(height: int = 48, width: int = 80) -> np.ndarray:
    """An RGB frame with structure (gradient, a block, noise), not a flat colour."""
    rng = np.random.default_rng(1)
    image = np.zeros((height, width, 3), dtype=np.uint8)
    image[..., 0] = np.linspace(0, 255, width, dtype=np.uint8)[None, :]
    image[..., 1] = np.linspace(0, 255, height, dtype=np.uint8)[:, None]
    image[10:30, 20:45] = (200, 40, 90)
    return np.clip(image.astype(int) + rng.integers(-10, 10, image.shape), 0, 255).astype(np.uint8)


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def png_bytes(image: np.ndarray) -> bytes:
    ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    assert ok
    return png.tobytes()


@pytest.fixture(scope="module")
def export(tmp_path_factory) -> Path:
    return make_export(tmp_path_factory.mktemp("stage3") / "export", action_head=True)


@pytest.fixture(scope="module")
def policy(export):
    from conla.models.policy import ConLAPolicy

    return ConLAPolicy.from_pretrained(export)


@pytest.fixture(autouse=True)
def no_key_in_the_environment(monkeypatch):
    monkeypatch.delenv(API_KEY_ENV, raising=False)


@pytest.fixture(scope="module")
def server(ray_cluster, export):
    """The served export, with the config's default host, an API key and batches of up to 4; Serve is
    shut down after the module."""
    cfg = build(
        ServeConfig,
        {
            "init": {"from": str(export)},
            "http": {"port": free_port()},
            "limits": {"max_request_bytes": MAX_BYTES},
            "replicas": {"cpus_per_replica": 1.0},
            "batching": {"max_batch_size": 4, "batch_wait_timeout_s": 0.05},
            "api_key": KEY,
            "log_level": "WARNING",  # no access line per request in the test output
        },
    )
    served = serve_policy(cfg, blocking=False)
    yield served
    served.shutdown()


@pytest.fixture()
def http():
    """A session that sends the server's API key."""
    with requests.Session() as session:
        session.headers.update(AUTH)
        yield session


# ----------------------------------------------------------------------------- answers


def test_png_request_matches_the_policy_in_process(server, policy):
    image = scene()
    action = request_action(server.url, image, INSTRUCTION, timeout=60, api_key=KEY)
    expected = policy.predict_action(image, INSTRUCTION)
    assert action.shape == (7,) and np.isfinite(action).all()
    assert np.allclose(action, expected)
    assert (policy.bins.low <= action).all() and (action <= policy.bins.high).all()
    assert action[6] in (0.0, 1.0)


def test_response_format_and_the_other_image_encodings(server, policy, http):
    image = scene()
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    jpeg_rgb = np.array(Image.open(io.BytesIO(jpeg.tobytes())).convert("RGB"))  # as served: Pillow
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    requests_and_images = [
        ({"image": image.tolist(), "instruction": INSTRUCTION}, image),  # a nested list
        ({"image": b64(jpeg.tobytes()), "instruction": INSTRUCTION}, jpeg_rgb),  # JPEG, decoded as served
        ({"image": "data:image/png;base64," + encode_image(image), "instruction": INSTRUCTION}, image),
        (
            {"image": b64(cv2.imencode(".png", grey)[1].tobytes()), "instruction": INSTRUCTION},
            np.dstack([grey] * 3),
        ),
    ]
    for payload, seen in requests_and_images:
        response = http.post(server.url, json=payload, timeout=60)
        assert response.status_code == 200, response.text
        body = response.json()
        assert set(body) == {"action", "gripper", "latency_ms"}
        assert len(body["action"]) == 7 and all(isinstance(v, float) for v in body["action"])
        assert body["gripper"] in (0, 1) and body["gripper"] == body["action"][6]
        assert body["latency_ms"] > 0
        assert np.allclose(body["action"], policy.predict_action(seen, INSTRUCTION))


def test_get_describes_the_served_policy(server, export, http):
    response = http.get(server.url, timeout=30)
    assert response.status_code == 200
    info = response.json()
    assert info["policy"] == str(export.resolve())
    assert info["head"] == "action" and info["image_size"] == 64 and info["action_dims"] == 7
    assert info["decoding"] == "autoregressive"  # the default; answered by predict_action's decoding
    assert info["limits"]["max_request_bytes"] == MAX_BYTES
    assert info["batching"] == {"max_batch_size": 4, "batch_wait_timeout_s": 0.05} and info["auth"] is True


def test_the_schema_is_at_openapi_json_and_docs(server, http):
    schema = http.get(server.url + "/openapi.json", timeout=30).json()
    post = schema["paths"]["/"]["post"]
    assert post["requestBody"]["content"]["application/json"]["schema"]["$ref"].endswith("/ActionRequest")
    assert post["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "/ActionResponse"
    )
    assert {"400", "401", "413"} <= set(post["responses"])
    models = schema["components"]["schemas"]
    request = models["ActionRequest"]
    assert set(request["properties"]) == {"image", "instruction"} and request["additionalProperties"] is False
    assert set(request["required"]) == {"image", "instruction"}
    assert set(models["ActionResponse"]["properties"]) == {"action", "gripper", "latency_ms"}
    assert "get" in schema["paths"]["/"] and set(models["ErrorResponse"]["properties"]) >= {"error"}
    docs = http.get(server.url + "/docs", timeout=30)
    assert docs.status_code == 200 and "swagger" in docs.text.lower() and "openapi.json" in docs.text


# ----------------------------------------------------------------------------- the API key


def test_every_request_needs_the_api_key(server):
    good = {"json": {"image": encode_image(scene()), "instruction": INSTRUCTION}, "timeout": 60}
    for headers in (
        {},
        {"Authorization": "Bearer wrong-key"},
        {"Authorization": KEY},
        {"Authorization": f"Basic {KEY}"},
    ):
        response = requests.post(server.url, headers=headers, **good)
        assert response.status_code == 401, (headers, response.text)
        assert "Authorization: Bearer" in response.json()["error"]
        assert response.headers["WWW-Authenticate"] == "Bearer"
    for path in ("", "/openapi.json", "/docs"):  # the info and the schema too
        assert requests.get(server.url + path, timeout=30).status_code == 401
    # A body over the limit without the key is refused for the key, unread.
    assert requests.post(server.url, data=b"x" * (MAX_BYTES + 1), timeout=30).status_code == 401
    assert requests.post(server.url, headers=AUTH, **good).status_code == 200
    with pytest.raises(ActionRequestError, match="API key") as err:
        request_action(server.url, scene(), INSTRUCTION, timeout=30, api_key="wrong-key")
    assert err.value.status == 401


def test_the_key_comes_from_the_config_or_the_environment_and_is_never_printed(monkeypatch):
    cfg = build(ServeConfig, {"api_key": KEY})
    assert cfg.resolved_api_key() == KEY and KEY not in dump_yaml(cfg)
    monkeypatch.setenv(API_KEY_ENV, "from-the-environment")
    assert ServeConfig().resolved_api_key() == "from-the-environment"
    assert cfg.resolved_api_key() == KEY  # the config's wins
    from conla.serve.deployment import ApiKey

    assert KEY not in repr(ApiKey(KEY))


def test_a_host_beyond_loopback_needs_a_key_and_is_refused_before_ray_starts(export, tmp_path, monkeypatch):
    for host in ("0.0.0.0", "192.0.2.1", "robot-host.example"):
        with pytest.raises(ConfigError, match="api_key") as err:
            build(ServeConfig, {"init": {"from": str(export)}, "http": {"host": host}})
        assert API_KEY_ENV in str(err.value) and host in str(err.value)
    for host in ("127.0.0.1", "::1", "localhost"):
        build(ServeConfig, {"http": {"host": host}})
    build(ServeConfig, {"http": {"host": "0.0.0.0"}, "api_key": KEY})
    monkeypatch.setenv(API_KEY_ENV, KEY)
    build(ServeConfig, {"http": {"host": "0.0.0.0"}})
    monkeypatch.delenv(API_KEY_ENV)
    # The command line: refused with one error line and status 2, and no Ray started.
    config = tmp_path / "serve.yaml"
    config.write_text(yaml.safe_dump({"init": {"from": str(export)}, "http": {"host": "0.0.0.0"}}))
    env = {k: v for k, v in os.environ.items() if k not in (API_KEY_ENV, "RAY_ADDRESS")}
    code = "import sys, conla.cli; rc = conla.cli.main(sys.argv[1:]); assert 'ray' not in sys.modules; sys.exit(rc)"
    done = subprocess.run(
        [sys.executable, "-c", code, "serve", "-c", str(config)],
        cwd=REPO,
        env={**env, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr
    assert "error: http.host: 0.0.0.0 is not a loopback address" in done.stderr and "api_key" in done.stderr


def test_binds_loopback_by_default(server):
    assert ServeConfig().http.host == "127.0.0.1"
    assert server.config.http.host == "127.0.0.1" and server.url.startswith("http://127.0.0.1:")
    port = server.config.http.port
    listening = {
        c.laddr.ip
        for c in psutil.net_connections(kind="inet")
        if c.laddr and c.laddr.port == port and c.status == psutil.CONN_LISTEN
    }
    assert listening == {"127.0.0.1"}


# ----------------------------------------------------------------------------- batches and load


def cases() -> list[tuple[np.ndarray, str]]:
    """Requests that differ in image size, content and instruction length (so batches pad them)."""
    rng = np.random.default_rng(5)
    sizes = [(48, 80), (64, 64), (30, 41)]
    texts = [INSTRUCTION, "go", "move the can to the left of the pot, then stop"]
    return [(rng.integers(0, 256, (*s, 3), dtype=np.uint8), t) for s, t in zip(sizes, texts, strict=True)]


def test_a_bounded_load_test_batches_and_answers_as_in_process(server, policy, http):
    work = cases()
    expected = [policy.predict_action(image, text) for image, text in work]
    before = http.get(server.url, timeout=30).json()["served"]
    result = load_test(server.url, work, requests=24, concurrency=4, expected=expected, api_key=KEY)
    assert result.errors == 0 and result.statuses == {"200": 24}, result
    assert result.equal is True and result.mismatches == 0
    assert 0 < result.p50_ms <= result.p99_ms and result.throughput > 0 and result.seconds > 0
    after = http.get(server.url, timeout=30).json()["served"]
    assert after["requests"] - before["requests"] == 24 + 4  # and the 4 of the warm-up
    assert (
        after["largest_batch"] > 1 and after["batches"] - before["batches"] < 28
    )  # requests shared forwards
    assert "24 requests at concurrency 4" in result.describe() and "all equal" in result.describe()
    with pytest.raises(ValueError, match="this machine only"):
        load_test("http://192.0.2.1:8000/act", work, requests=1, concurrency=1)


# ----------------------------------------------------------------------------- refusals


def png_header(width: int, height: int) -> bytes:
    """A PNG signature and IHDR claiming width x height, with one tiny IDAT: a small file for a huge image."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0"))
        + chunk(b"IEND", b"")
    )


def bad_crc(png: bytes) -> bytes:
    """The PNG with one byte of its first IDAT's data flipped (its CRC no longer matches)."""
    i = png.index(b"IDAT") + 8
    return png[:i] + bytes([png[i] ^ 0xFF]) + png[i + 1 :]


def webp_bytes() -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(scene()).save(buffer, format="WEBP")
    return buffer.getvalue()


PNG = png_bytes(scene())
GOOD_IMAGE = b64(PNG)


def oversized_chunks():
    """A body with no Content-Length (chunked), so only the server's byte count can stop it."""
    for _ in range(MAX_BYTES // 4096 + 2):
        yield b"x" * 4096


BAD_REQUESTS = {
    "not JSON": ({"data": b"{not json", "headers": {"Content-Type": "application/json"}}, 400, "not JSON"),
    "a JSON list": ({"json": [GOOD_IMAGE, INSTRUCTION]}, 400, "JSON object"),
    "a JSON string": ({"json": "pick it up"}, 400, "JSON object"),
    "missing instruction": ({"json": {"image": GOOD_IMAGE}}, 400, "instruction: missing"),
    "empty instruction": ({"json": {"image": GOOD_IMAGE, "instruction": "  "}}, 400, "instruction: empty"),
    "instruction not a string": ({"json": {"image": GOOD_IMAGE, "instruction": 7}}, 400, "must be a string"),
    "instruction too long": ({"json": {"image": GOOD_IMAGE, "instruction": "a" * 513}}, 400, "limit is 512"),
    "unknown key": (
        {"json": {"image": GOOD_IMAGE, "instruction": INSTRUCTION, "instrution": "x"}},
        400,
        "unknown keys",
    ),
    "missing image": ({"json": {"instruction": INSTRUCTION}}, 400, "image: missing"),
    "image a number": ({"json": {"image": 42, "instruction": INSTRUCTION}}, 400, "base64 string or"),
    "image not base64": (
        {"json": {"image": "%%% not base64 %%%", "instruction": INSTRUCTION}},
        400,
        "base64",
    ),
    "base64 of non-image bytes": (
        {"json": {"image": b64(b"GIF89a and other bytes"), "instruction": INSTRUCTION}},
        400,
        "not a PNG or JPEG",
    ),
    "truncated PNG": ({"json": {"image": b64(PNG[:60]), "instruction": INSTRUCTION}}, 400, "corrupt"),
    "PNG with a bad checksum": (
        {"json": {"image": b64(bad_crc(PNG)), "instruction": INSTRUCTION}},
        400,
        "corrupt",
    ),
    "WebP bytes": (
        {"json": {"image": b64(webp_bytes()), "instruction": INSTRUCTION}},
        400,
        "not a PNG or JPEG",
    ),
    "decompression bomb": (
        {"json": {"image": b64(png_header(100_000, 100_000)), "instruction": INSTRUCTION}},
        413,
        "limit is 1024",
    ),
    "wide PNG header over the side limit": (
        {"json": {"image": b64(png_header(4000, 10)), "instruction": INSTRUCTION}},
        413,
        "4000x10 pixels",
    ),
    "image over the side limit": (
        {"json": {"image": b64(png_bytes(np.zeros((2, 1025, 3), np.uint8))), "instruction": INSTRUCTION}},
        413,
        "limit is 1024",
    ),
    "list image of the wrong shape": (
        {"json": {"image": [[1, 2], [3, 4]], "instruction": INSTRUCTION}},
        400,
        "(H, W, 3)",
    ),
    "list image out of range": (
        {"json": {"image": [[[0, 0, 300]]], "instruction": INSTRUCTION}},
        400,
        "0-255",
    ),
    "list image of floats": (
        {"json": {"image": [[[0.5, 0, 0]]], "instruction": INSTRUCTION}},
        400,
        "integers",
    ),
    "ragged list image": (
        {"json": {"image": [[[0, 0, 0]], [[0, 0]]], "instruction": INSTRUCTION}},
        400,
        "image",
    ),
    "body over the byte limit": ({"data": b"x" * (MAX_BYTES + 1)}, 413, "limit is"),
    "chunked body over the byte limit": ({"data": oversized_chunks()}, 413, "over"),
}


@pytest.mark.parametrize("case", list(BAD_REQUESTS), ids=list(BAD_REQUESTS))
def test_bad_requests_get_a_clear_error(server, http, case):
    kwargs, status, message = BAD_REQUESTS[case]
    response = http.post(server.url, timeout=60, **kwargs)
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert message in error
    assert "Traceback" not in response.text


def test_other_methods_and_paths_are_refused(server, http):
    response = http.put(server.url, json={}, timeout=30)
    assert response.status_code == 405 and "POST" in response.json()["error"]
    assert "POST" in response.headers["Allow"]
    response = http.get(server.url + "/other", timeout=30)
    assert response.status_code == 404 and "no such path" in response.json()["error"]


def test_client_raises_the_servers_message(server):
    with pytest.raises(ActionRequestError, match="instruction: empty") as err:
        request_action(server.url, scene(), "", timeout=30, api_key=KEY)
    assert err.value.status == 400


# ----------------------------------------------------------------------------- serve run / serve deploy


def test_the_builder_is_importable_as_serve_run_imports_it_and_builds_the_app(export):
    from ray._common.utils import import_attr
    from ray.serve import Application
    from ray.serve._private.api import call_user_app_builder_with_args_if_necessary

    builder = import_attr("conla.serve:app")  # what `serve run conla.serve:app ...` and `serve deploy` do
    args = {  # as `serve run` passes them: strings
        "init_from": str(export),
        "batching.max_batch_size": "2",
        "replicas.autoscaling": "{min_replicas: 1, max_replicas: 3, target_ongoing_requests: 1.5}",
    }
    app = call_user_app_builder_with_args_if_necessary(builder, args)
    assert isinstance(app, Application)
    deployment = app._bound_deployment  # private: the only way to read the options back
    assert deployment.name == "ConLAPolicy"
    options = deployment._deployment_config
    assert (
        options.autoscaling_config.max_replicas == 3
        and options.autoscaling_config.target_ongoing_requests == 1.5
    )
    assert options.max_ongoing_requests >= 4
    # A config file's args are typed mappings; `config` is a YAML file underneath.
    cfg = config_from_args(
        {
            "config": str(REPO / "configs/local/serve.yaml"),
            "init_from": "/x",
            "batching": {"max_batch_size": 1},
        }
    )
    assert cfg.init.from_ == "/x" and cfg.batching.max_batch_size == 1 and cfg.http.port == 8000
    with pytest.raises(ConfigError, match="init.from"):
        builder({"init_from": str(export.parent / "missing")})
    with pytest.raises(ConfigError, match="unknown key 'batching.max_batch'"):
        config_from_args({"batching.max_batch": "2"})


def test_the_serve_deploy_config_is_valid_for_serve_and_its_args_build():
    from ray.serve.schema import ServeDeploySchema

    path = REPO / "configs" / "serve" / "policy.yaml"
    data = yaml.safe_load(path.read_text())
    schema = ServeDeploySchema.model_validate(data)
    (application,) = schema.applications
    assert application.import_path == "conla.serve:app" and application.route_prefix == "/act"
    cfg = config_from_args(application.args)
    assert cfg.init.from_ and Path(cfg.init.from_).is_absolute()
    assert data["http_options"]["host"] == "127.0.0.1"


# ----------------------------------------------------------------------------- config checks (no Serve)


def test_check_refuses_a_stage2_export(tmp_path):
    latent = make_export(tmp_path / "stage2" / "export", action_head=False)
    cfg = build(ServeConfig, {"init": {"from": str(latent)}})
    with pytest.raises(ConfigError, match="stage-2") as err:
        check_serve(cfg)
    assert str(latent.resolve()) in str(err.value) and "conla stage3" in str(err.value)


def test_check_wants_the_fed_back_embeddings_of_an_autoregressive_export(export, tmp_path):
    import json
    import shutil

    copy = Path(shutil.copytree(export, tmp_path / "export"))
    (copy / "feedback.safetensors").unlink()
    with pytest.raises(ConfigError, match="lacks feedback.safetensors"):
        check_serve(build(ServeConfig, {"init": {"from": str(copy)}, "http": {"port": free_port()}}))
    # An export from before the decoding was recorded was trained (and is served) as parallel.
    payload = json.loads((copy / "policy.json").read_text())
    del payload["spec"]["decoding"]
    (copy / "policy.json").write_text(json.dumps(payload))
    info = check_serve(build(ServeConfig, {"init": {"from": str(copy)}, "http": {"port": free_port()}}))
    assert "decoding" not in info["spec"]


def test_check_takes_an_export_written_before_safetensors(export, tmp_path):
    """Earlier versions wrote head.pt and feedback.pt; from_pretrained still loads them."""
    import shutil

    import torch
    from safetensors.torch import load_file

    copy = Path(shutil.copytree(export, tmp_path / "export"))
    for name in ("head", "feedback"):
        torch.save(load_file(copy / f"{name}.safetensors"), copy / f"{name}.pt")
        (copy / f"{name}.safetensors").unlink()
    info = check_serve(build(ServeConfig, {"init": {"from": str(copy)}, "http": {"port": free_port()}}))
    assert info["export"] == str(copy.resolve())
    (copy / "head.pt").unlink()
    with pytest.raises(ConfigError, match="lacks head.safetensors"):
        check_serve(build(ServeConfig, {"init": {"from": str(copy)}, "http": {"port": free_port()}}))


def test_check_refuses_a_missing_folder(tmp_path):
    missing = tmp_path / "no" / "export"
    with pytest.raises(ConfigError, match="init.from") as err:
        check_serve(build(ServeConfig, {"init": {"from": str(missing)}}))
    assert str(missing) in str(err.value)
    with pytest.raises(ConfigError, match="init.from: give"):
        check_serve(ServeConfig())


def test_check_warns_when_not_loopback(export, capsys):
    cfg = build(
        ServeConfig,
        {"init": {"from": str(export)}, "http": {"host": "0.0.0.0", "port": free_port()}, "api_key": KEY},
    )
    info = check_serve(cfg)
    assert not info["loopback"] and info["url"].startswith("http://127.0.0.1:")
    assert "not a loopback address" in capsys.readouterr().err


def test_host_and_port_are_checked(export):
    with pytest.raises(ConfigError, match="http.host: 'no-such-host.invalid' is neither"):
        check_serve(
            build(
                ServeConfig,
                {"init": {"from": str(export)}, "http": {"host": "no-such-host.invalid"}, "api_key": KEY},
            )
        )
    with pytest.raises(ConfigError, match="not an address of this machine"):
        check_port_free("192.0.2.1", free_port(), "192.0.2.1")  # TEST-NET-1: never local
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ConfigError, match=f"http.port: cannot listen on 127.0.0.1:{port}"):
            check_port_free("127.0.0.1", port, "127.0.0.1")


@pytest.mark.parametrize(
    "override, key",
    [
        ({"http": {"port": 70000}}, "http.port"),
        ({"http": {"route_prefix": "act"}}, "http.route_prefix"),
        ({"http": {"host": "http://0.0.0.0"}}, "http.host"),
        ({"limits": {"max_request_bytes": 10}}, "limits.max_request_bytes"),
        ({"replicas": {"num_replicas": 0}}, "replicas.num_replicas"),
        ({"replicas": {"cpus_per_replica": 0}}, "replicas.cpus_per_replica"),
        ({"replicas": {"autoscaling": {"max_replicas": 0}}}, "replicas.autoscaling.max_replicas"),
        (
            {"replicas": {"autoscaling": {"min_replicas": 3, "max_replicas": 2}}},
            "replicas.autoscaling.max_replicas",
        ),
        ({"replicas": {"autoscaling": {"min_replicas": -1}}}, "replicas.autoscaling.min_replicas"),
        (
            {"replicas": {"autoscaling": {"target_ongoing_requests": 0}}},
            "replicas.autoscaling.target_ongoing_requests",
        ),
        ({"replicas": {"num_replicas": 2, "autoscaling": {}}}, "replicas.num_replicas"),
        ({"batching": {"max_batch_size": 0}}, "batching.max_batch_size"),
        ({"batching": {"batch_wait_timeout_s": -1}}, "batching.batch_wait_timeout_s"),
        ({"api_key": " key "}, "api_key"),
    ],
)
def test_bad_config_values_name_their_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        build(ServeConfig, override)
