"""The Ray Serve deployment: a FastAPI ingress (``POST`` predicts, ``GET`` describes, ``/docs`` and
``/openapi.json`` show the schema) over a replica that loads the export once and predicts batches of
requests with ``@serve.batch``; and the app that binds the config's replicas, autoscaling, batching
and resources to it.

Before a request reaches a route, :class:`RequestGate` checks its API key (when one is set) and
counts its body against ``limits.max_request_bytes``, so neither an unauthenticated client nor an
oversized body costs more than its headers and the limit.
"""

# No `from __future__ import annotations` here: FastAPI reads the routes' annotations at import
# (Serve's class-based views keep them as written), and a string annotation makes the request body a
# query parameter.
import asyncio
import dataclasses
import hmac
import logging
import time
from typing import Any

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from ray import serve
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException

from conla.serve.config import BatchingConfig, LimitsConfig, ServeConfig
from conla.serve.protocol import (
    REQUEST_FORMAT,
    ActionRequest,
    ActionResponse,
    ErrorResponse,
    InfoResponse,
    RequestError,
    action_response,
    body_too_large,
    check_request,
    error_details,
    validation_message,
)

DEPLOYMENT_NAME = "ConLAPolicy"

logger = logging.getLogger("ray.serve")


class ApiKey:
    """The API key as the replicas get it: its repr never shows it (logs, tracebacks)."""

    def __init__(self, value: str):
        self.value = value

    def __bool__(self) -> bool:
        return bool(self.value)

    def __repr__(self) -> str:
        return "ApiKey(***)" if self.value else "ApiKey(none)"


def error(
    status: int, message: str, detail: Any = None, headers: dict[str, str] | None = None
) -> JSONResponse:
    body = {"error": message} if detail is None else {"error": message, "detail": detail}
    return JSONResponse(body, status_code=status, headers=headers)


class RequestGate:
    """ASGI middleware in front of every route: the bearer token (401 without the right one), then
    the body's size (413 by Content-Length before reading, or counted while a chunked body arrives).
    It asks the replica serving the request for its key and limits."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        root = scope.get("root_path", "")
        if scope["path"] == root and root not in ("", "/"):
            # `{route_prefix}` itself is the route "/" (not a 307 redirect to `{route_prefix}/`).
            scope = {**scope, "path": root + "/", "raw_path": (root + "/").encode()}
        server = serve.get_replica_context().servable_object
        headers = Headers(scope=scope)
        if server.api_key and not authorized(headers.get("authorization"), server.api_key.value):
            response = error(
                401,
                "missing or wrong API key: send the header `Authorization: Bearer <key>` "
                "(the server's api_key or CONLA_SERVE_API_KEY)",
                headers={"WWW-Authenticate": "Bearer"},
            )
            return await response(scope, receive, send)
        limit = server.limits.max_request_bytes
        declared = headers.get("content-length")
        if declared is not None:
            if not declared.strip().isdigit():
                return await error(400, f"Content-Length {declared!r} is not a number")(scope, receive, send)
            if int(declared) > limit:
                return await error(413, body_too_large(limit, declared).message)(scope, receive, send)
        total = 0

        async def counted():
            nonlocal total
            message = await receive()
            if message["type"] == "http.request":
                total += len(message.get("body", b""))
                if total > limit:
                    # FastAPI re-raises an HTTPException from reading the body; the handler below answers.
                    raise StarletteHTTPException(413, body_too_large(limit).message)
            return message

        await self.app(scope, counted, send)


def authorized(header: str | None, key: str) -> bool:
    """Whether an ``Authorization`` header carries ``Bearer <key>`` (compared in constant time)."""
    scheme, _, token = (header or "").strip().partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(token.strip().encode(), key.encode())


api = FastAPI(
    title="ConLA policy",
    summary="A stage-3 ConLA policy: one camera frame and an instruction in, the next 7-D robot action out.",
    description='Errors are `{"error": "..."}` with status 400, 401, 404, 405, 413 or 500 (docs/serve.md).',
    version="1",
)
api.add_middleware(RequestGate)


@api.exception_handler(RequestError)
async def _request_error(request: Request, err: RequestError) -> JSONResponse:
    return error(err.status, err.message)


@api.exception_handler(RequestValidationError)
async def _validation_error(request: Request, err: RequestValidationError) -> JSONResponse:
    errors = list(err.errors())
    return error(400, validation_message(errors), error_details(errors))


@api.exception_handler(StarletteHTTPException)
async def _http_error(request: Request, err: StarletteHTTPException) -> JSONResponse:
    root = request.scope.get("root_path", "") or "/"
    if err.status_code == 404:
        message = f"no such path {request.url.path}; use {root} (or {root.rstrip('/')}/docs)"
    elif err.status_code == 405:
        message = f"method {request.method} not allowed; POST an action request or GET the info"
        return error(405, message, headers={"Allow": "GET, POST"})
    else:
        message = str(err.detail)
    return error(err.status_code, message, headers=getattr(err, "headers", None))


@api.exception_handler(Exception)
async def _internal_error(request: Request, err: Exception) -> JSONResponse:
    logger.exception("conla serve: request failed")  # the replica log has the traceback, never the client
    return error(500, f"internal error ({type(err).__name__}); see the server log")


ERRORS = {
    400: {"model": ErrorResponse, "description": "a bad request: what was wrong"},
    401: {"model": ErrorResponse, "description": "an API key is set and the request lacks it"},
    413: {"model": ErrorResponse, "description": "the body or the image is over its limit"},
}


@serve.ingress(api)
class PolicyServer:
    """A Serve replica: the policy loaded once; POST predicts (in batches), GET describes."""

    def __init__(
        self,
        export: str,
        limits: LimitsConfig,
        batching: BatchingConfig,
        api_key: ApiKey,
        use_gpu: bool = False,
        cpus: float = 1.0,
        fetched: dict[str, str] | None = None,
    ):
        import torch

        from conla import storage
        from conla.models.policy import ConLAPolicy

        storage.node_copies(fetched)  # an export from an object store, on this replica's node too
        if not use_gpu:
            torch.set_num_threads(max(1, int(cpus)))  # the replica's CPU reservation, no more
        self.export = export
        self.limits = limits
        self.batching = batching
        self.api_key = api_key
        self.policy = ConLAPolicy.from_pretrained(export, device="cuda" if use_gpu else "cpu")
        self.served = {"requests": 0, "batches": 0, "largest_batch": 0}  # this replica's, since it started
        self.predict.set_max_batch_size(batching.max_batch_size)
        self.predict.set_batch_wait_timeout_s(batching.batch_wait_timeout_s)

    @api.get("/", response_model=InfoResponse, responses={401: ERRORS[401]})
    def info(self) -> dict[str, Any]:
        """What is served: the export, its head and decoding, the input size and the limits."""
        return {
            "status": "ok",
            "policy": self.export,
            "head": self.policy.spec.head,
            "image_size": self.policy.image_size,
            "action_dims": self.policy.spec.num_tokens,
            "decoding": self.policy.spec.decoding,
            "limits": dataclasses.asdict(self.limits),
            "batching": dataclasses.asdict(self.batching),
            "auth": bool(self.api_key),
            "served": dict(self.served),
            "request": dict(REQUEST_FORMAT),
        }

    @api.post("/", response_model=ActionResponse, responses=ERRORS)
    async def act(self, body: ActionRequest) -> dict[str, Any]:
        """The next action for one camera frame and an instruction."""
        start = time.perf_counter()
        image, instruction = await asyncio.to_thread(check_request, body, self.limits)
        action = await self.predict(image, instruction)
        return action_response(action, (time.perf_counter() - start) * 1000.0)

    @serve.batch(max_batch_size=8, batch_wait_timeout_s=0.005)  # the config's values are set in __init__
    async def predict(self, images: list[np.ndarray], instructions: list[str]) -> list[np.ndarray]:
        """The requests gathered by ``@serve.batch``, in one forward of ``predict_actions`` (row i is
        ``predict_action(images[i], instructions[i])``: served and in-process actions are the same)."""
        actions = await asyncio.to_thread(self.policy.predict_actions, images, instructions)
        self.served["requests"] += len(images)
        self.served["batches"] += 1
        self.served["largest_batch"] = max(self.served["largest_batch"], len(images))
        return list(actions)


def build_app(cfg: ServeConfig, export: str, fetched: dict[str, str] | None = None):
    """The Serve application: the deployment with the config's replicas (or autoscaling), batching,
    resources and API key bound in."""
    r, b = cfg.replicas, cfg.batching
    deployment = serve.deployment(
        PolicyServer,
        name=DEPLOYMENT_NAME,
        **r.deployment_options(),
        # Room for a full batch and the next one's requests; Serve's default (5) would cap the batch.
        max_ongoing_requests=max(8, 2 * b.max_batch_size),
        ray_actor_options={"num_cpus": r.cpus_per_replica, "num_gpus": 1 if r.use_gpu else 0},
        max_constructor_retry_count=3,  # a policy that fails to load fails fast, not 20 times
        logging_config={"log_level": cfg.log_level},
    )
    return deployment.bind(
        export, cfg.limits, b, ApiKey(cfg.resolved_api_key()), r.use_gpu, r.cpus_per_replica, fetched
    )
