"""The Ray Serve deployment: a replica that loads the export once and answers the HTTP API (POST
predicts, GET describes), and the app that binds the config's replicas and resources to it."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from conla.serve.config import LimitsConfig, ServeConfig
from conla.serve.protocol import REQUEST_FORMAT, RequestError, action_response, parse_request, read_body

if TYPE_CHECKING:
    from starlette.requests import Request
    from starlette.responses import JSONResponse

APP_NAME = "conla-policy"
DEPLOYMENT_NAME = "ConLAPolicy"

logger = logging.getLogger("ray.serve")


class PolicyServer:
    """A Serve replica: the policy loaded once; POST predicts, GET describes."""

    def __init__(self, export: str, limits: LimitsConfig, use_gpu: bool = False, cpus: float = 1.0):
        import torch

        from conla.models.policy import ConLAPolicy

        if not use_gpu:
            torch.set_num_threads(max(1, int(cpus)))  # the replica's CPU reservation, no more
        self.export = export
        self.limits = limits
        self.policy = ConLAPolicy.from_pretrained(export, device="cuda" if use_gpu else "cpu")
        self.lock = threading.Lock()  # one prediction at a time: parallelism comes from replicas

    def info(self) -> dict[str, Any]:
        return {
            "status": "ok",
            "policy": self.export,
            "head": self.policy.spec.head,
            "image_size": self.policy.image_size,
            "action_dims": self.policy.spec.num_tokens,
            "decoding": self.policy.spec.decoding,
            "limits": dataclasses.asdict(self.limits),
            "request": dict(REQUEST_FORMAT),
        }

    def predict(self, image: np.ndarray, instruction: str) -> np.ndarray:
        # predict_action, not a decoding of the server's own: served and in-process actions are the same.
        with self.lock:
            return self.policy.predict_action(image, instruction)

    async def __call__(self, request: Request) -> JSONResponse:
        from starlette.responses import JSONResponse

        start = time.perf_counter()
        try:
            path, root = request.scope.get("path", ""), request.scope.get("root_path", "")
            if path.startswith(root) and path[len(root) :] not in ("", "/"):
                return JSONResponse({"error": f"no such path {path}; use {root or '/'}"}, status_code=404)
            if request.method == "GET":
                return JSONResponse(self.info())
            if request.method != "POST":
                return JSONResponse(
                    {"error": f"method {request.method} not allowed; POST an action request or GET the info"},
                    status_code=405,
                    headers={"Allow": "GET, POST"},
                )
            body = await read_body(request, self.limits.max_request_bytes)
            image, instruction = parse_request(body, self.limits)
            action = await asyncio.to_thread(self.predict, image, instruction)
        except RequestError as err:
            return JSONResponse({"error": err.message}, status_code=err.status)
        except Exception as err:  # never a traceback to the client; the replica log has it
            logger.exception("conla serve: request failed")
            return JSONResponse(
                {"error": f"internal error ({type(err).__name__}); see the server log"}, status_code=500
            )
        return JSONResponse(action_response(action, (time.perf_counter() - start) * 1000.0))


def build_app(cfg: ServeConfig, export: str):
    """The Serve application: the deployment with the config's replicas and resources bound in."""
    from ray import serve

    r = cfg.replicas
    deployment = serve.deployment(
        PolicyServer,
        name=DEPLOYMENT_NAME,
        num_replicas=r.num_replicas,
        ray_actor_options={"num_cpus": r.cpus_per_replica, "num_gpus": 1 if r.use_gpu else 0},
        max_constructor_retry_count=3,  # a policy that fails to load fails fast, not 20 times
    )
    return deployment.bind(export, cfg.limits, r.use_gpu, r.cpus_per_replica)
