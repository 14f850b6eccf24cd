"""``conla serve``: a real Ray Serve app on the session's local cluster, answering real HTTP requests.

One app is started for the module (a tiny random stage-3 export) and shut down at its end, so other
tests find no Serve running. The served actions must equal the in-process policy's, to the bit of a bin.
"""

from __future__ import annotations

import base64
import socket
from pathlib import Path

import cv2
import numpy as np
import psutil
import pytest
import requests

from conla.config import ConfigError, build
from conla.serve import (
    ActionRequestError,
    ServeConfig,
    check_serve,
    encode_image,
    request_action,
    serve_policy,
)
from conla.serve.checks import check_port_free

MAX_BYTES = 256 * 1024  # small, so the over-the-limit bodies are cheap to send
INSTRUCTION = "put the spoon in the pot"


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


@pytest.fixture(scope="module")
def server(ray_cluster, export):
    """The served export, with the config's default host; Serve is shut down after the module."""
    cfg = build(
        ServeConfig,
        {
            "init": {"from": str(export)},
            "http": {"port": free_port()},
            "limits": {"max_request_bytes": MAX_BYTES},
            "replicas": {"cpus_per_replica": 1.0},
            "log_level": "WARNING",  # no access line per request in the test output
        },
    )
    served = serve_policy(cfg, blocking=False)
    yield served
    served.shutdown()


# ----------------------------------------------------------------------------- answers


def test_png_request_matches_the_policy_in_process(server, policy):
    image = scene()
    action = request_action(server.url, image, INSTRUCTION, timeout=60)
    expected = policy.predict_action(image, INSTRUCTION)
    assert action.shape == (7,) and np.isfinite(action).all()
    assert np.allclose(action, expected)
    assert (policy.bins.low <= action).all() and (action <= policy.bins.high).all()
    assert action[6] in (0.0, 1.0)


def test_response_format_and_the_other_image_encodings(server, policy):
    image = scene()
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    jpeg_rgb = cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    requests_and_images = [
        ({"image": image.tolist(), "instruction": INSTRUCTION}, image),  # a nested list
        ({"image": b64(jpeg.tobytes()), "instruction": INSTRUCTION}, jpeg_rgb),  # JPEG, decoded as served
        ({"image": "data:image/png;base64," + encode_image(image), "instruction": INSTRUCTION}, image),
    ]
    for payload, seen in requests_and_images:
        response = requests.post(server.url, json=payload, timeout=60)
        assert response.status_code == 200, response.text
        body = response.json()
        assert set(body) == {"action", "gripper", "latency_ms"}
        assert len(body["action"]) == 7 and all(isinstance(v, float) for v in body["action"])
        assert body["gripper"] in (0, 1) and body["gripper"] == body["action"][6]
        assert body["latency_ms"] > 0
        assert np.allclose(body["action"], policy.predict_action(seen, INSTRUCTION))


def test_get_describes_the_served_policy(server, export):
    response = requests.get(server.url, timeout=30)
    assert response.status_code == 200
    info = response.json()
    assert info["policy"] == str(export.resolve())
    assert info["head"] == "action" and info["image_size"] == 64 and info["action_dims"] == 7
    assert info["decoding"] == "autoregressive"  # the default; answered by predict_action's decoding
    assert info["limits"]["max_request_bytes"] == MAX_BYTES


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


# ----------------------------------------------------------------------------- refusals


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
def test_bad_requests_get_a_clear_error(server, case):
    kwargs, status, message = BAD_REQUESTS[case]
    response = requests.post(server.url, timeout=60, **kwargs)
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert message in error
    assert "Traceback" not in response.text


def test_other_methods_and_paths_are_refused(server):
    response = requests.put(server.url, json={}, timeout=30)
    assert response.status_code == 405 and "POST" in response.json()["error"]
    response = requests.get(server.url + "/other", timeout=30)
    assert response.status_code == 404 and "no such path" in response.json()["error"]


def test_client_raises_the_servers_message(server):
    with pytest.raises(ActionRequestError, match="instruction: empty") as err:
        request_action(server.url, scene(), "", timeout=30)
    assert err.value.status == 400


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
        ServeConfig, {"init": {"from": str(export)}, "http": {"host": "0.0.0.0", "port": free_port()}}
    )
    info = check_serve(cfg)
    assert not info["loopback"] and info["url"].startswith("http://127.0.0.1:")
    assert "not a loopback address" in capsys.readouterr().err


def test_host_and_port_are_checked(export):
    with pytest.raises(ConfigError, match="http.host"):
        check_serve(
            build(ServeConfig, {"init": {"from": str(export)}, "http": {"host": "no-such-host.invalid"}})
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
    ],
)
def test_bad_config_values_name_their_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        build(ServeConfig, override)
