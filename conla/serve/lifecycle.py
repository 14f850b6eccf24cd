"""``conla serve``: start Ray Serve with the policy app, print where it answers, serve until Ctrl-C,
then shut Serve down.

Run with::

    conla serve -c configs/local/serve.yaml [key=value ...]
"""

from __future__ import annotations

import dataclasses
import time

from conla.config import UserError
from conla.job import Job
from conla.serve.checks import check_serve
from conla.serve.config import HttpConfig, ServeConfig

APP_NAME = "conla-policy"  # the Serve application's name (conla.serve.deployment imports Ray: not here)


@dataclasses.dataclass
class ServedPolicy:
    """A running Serve app: where it answers, and how to stop it."""

    url: str
    export: str
    config: ServeConfig
    started_ray: bool = False

    def curl_example(self) -> str:
        auth = ' -H "Authorization: Bearer $CONLA_SERVE_API_KEY"' if self.config.resolved_api_key() else ""
        return (
            'printf \'{"instruction": "put the spoon in the pot", "image": "%s"}\' '
            f"\"$(base64 < frame.png | tr -d '\\n')\" | curl -s {self.url}{auth} "
            "-H 'Content-Type: application/json' --data-binary @-"
        )

    def describe(self) -> str:
        r, b = self.config.replicas, self.config.batching
        a = r.autoscaling
        replicas = (
            f"{a.min_replicas}-{a.max_replicas} replicas, autoscaled" if a else f"{r.num_replicas} replica(s)"
        )
        keyed = bool(self.config.resolved_api_key())
        auth = ' -H "Authorization: Bearer $CONLA_SERVE_API_KEY"' if keyed else ""
        return "\n".join(
            [
                f"serving {self.export} at {self.url} ({replicas}, {r.cpus_per_replica} "
                f"CPU{', 1 GPU' if r.use_gpu else ''} each; batches of up to {b.max_batch_size}; "
                f"{'API key required' if keyed else 'no API key'})",
                f"  info:   curl -s {self.url}{auth}",
                f"  schema: {self.url}/docs, {self.url}/openapi.json",
                f"  action: {self.curl_example()}",
                "  python: from conla.serve import request_action; "
                f"request_action({self.url!r}, rgb_frame, 'put the spoon in the pot'"
                f"{', api_key=KEY' if keyed else ''})",
            ]
        )

    def shutdown(self) -> None:
        """Stop Serve (its controller, proxies and replicas), and Ray when serving started it."""
        import ray
        from ray import serve

        serve.shutdown()
        if self.started_ray:
            ray.shutdown()


def serve_policy(
    cfg: ServeConfig, blocking: bool = True, fetched: dict[str, str] | None = None
) -> ServedPolicy:
    """Start Serve and the policy app; print the URL and a curl example. ``blocking``: serve until
    Ctrl-C, then shut Serve down. Otherwise return at once; call ``.shutdown()`` on the result.
    ``fetched``: an export copied from an object store (``JobContext.fetched``), which a replica on
    another node copies too."""
    from ray import serve

    from conla.ray_utils import ensure_ray
    from conla.serve.deployment import build_app

    info = check_serve(cfg)
    started_ray = ensure_ray(cfg.ray)
    logging_config = {"log_level": cfg.log_level}
    serve.start(http_options={"host": cfg.http.host, "port": cfg.http.port}, logging_config=logging_config)
    _check_serve_http(cfg.http)
    serve.run(
        build_app(cfg, info["export"], fetched),
        name=APP_NAME,
        route_prefix=cfg.http.route_prefix,
        logging_config=logging_config,
    )
    served = ServedPolicy(url=info["url"], export=info["export"], config=cfg, started_ray=started_ray)
    print(served.describe(), flush=True)
    if not blocking:
        return served
    print("Ctrl-C stops the server.", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        print("stopping the server", flush=True)
    finally:
        served.shutdown()
    return served


def _check_serve_http(http: HttpConfig) -> None:
    """Serve keeps the HTTP options it first started with: refuse to report a URL it does not serve."""
    try:
        from ray.serve.context import _get_global_client  # private: no public query in Ray 2.60

        current = _get_global_client().http_config
        host, port = current.host, current.port
    except Exception:
        return
    if (host, port) != (http.host, http.port):
        raise UserError(
            f"Ray Serve already runs in this cluster on {host}:{port}, and its HTTP address cannot change "
            f"while it runs; use http.host={host} http.port={port}, or stop it first (`serve shutdown`)"
        )


SERVE = Job(
    name="serve",
    config=ServeConfig,
    body=lambda ctx: serve_policy(
        ctx.cfg, fetched=ctx.fetched
    ),  # checks, prints the URL and a curl example, blocks until Ctrl-C
    help="the stage-3 policy over HTTP (Ray Serve), 127.0.0.1 by default",
    uses_output=False,
    tracked=False,
    ray=False,  # serve_policy starts Ray itself, and stops it with the server when it started it
    describe=lambda served: "",
)
