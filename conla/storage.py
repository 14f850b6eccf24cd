"""Where data lives: a local path or an object-store URI (``s3://``, ``gs://``, ``abfs://``), through
one pyarrow filesystem.

Every config key that names data (``dataset.*``, ``data.dir``, ``init.from``, ``output.dir``) goes
through :func:`resolve`, which turns it into a ``(pyarrow.fs.FileSystem, path)``: a plain path (or
``file://``) stays on the local disk, a URI goes to ``pyarrow.fs.FileSystem.from_uri``. Endpoint and
credentials come from the standard environment only, never from a config file:

- S3 and S3-compatible stores: ``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY`` (or
  ``AWS_PROFILE``, ``~/.aws/credentials``, a web-identity token, container credentials),
  ``AWS_REGION`` / ``AWS_DEFAULT_REGION``, and ``AWS_ENDPOINT_URL`` (``AWS_ENDPOINT_URL_S3`` wins)
  for a store other than AWS (MinIO, Ceph, a test server). pyarrow's S3 client does not read the
  endpoint variable itself, so it is passed as ``endpoint_override``. A request the store refuses
  for a while (503 SlowDown, a 500, a dropped connection) is retried by the AWS SDK's standard
  strategy, up to ``CONLA_S3_MAX_ATTEMPTS`` attempts in all (default 10, backoff up to 20 s apart:
  about a minute and a half of refusals is ridden out). A read that still fails then raises
  :class:`StoreUnavailable` (not a reason to reject a clip).
- Google Cloud Storage: ``GOOGLE_APPLICATION_CREDENTIALS`` or gcloud's application default
  credentials.
- Azure (``abfs://container@account.dfs.core.windows.net/path``): ``AZURE_STORAGE_ACCOUNT_KEY``,
  a service principal (``AZURE_CLIENT_ID`` ...) or a managed identity's environment.

:func:`check` fails before any work when a URI has a scheme no filesystem takes or when no
credentials can be found, with a :class:`~conla.config.ConfigError` naming the key.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pyarrow.fs as pafs

from conla.config import ConfigError

REMOTE_SCHEMES = ("s3", "gs", "gcs", "abfs", "abfss")
# Where the store is, not who may use it: safe to hand to other processes (Ray Train workers).
ENDPOINT_ENV = (
    "AWS_ENDPOINT_URL",
    "AWS_ENDPOINT_URL_S3",
    "MLFLOW_S3_ENDPOINT_URL",
    "AWS_REGION",
    "AWS_DEFAULT_REGION",
    "CONLA_S3_MAX_ATTEMPTS",
)
S3_MAX_ATTEMPTS = 10
# What the AWS SDK says (through pyarrow) when the store, not the request, is at fault.
TRANSIENT_ERRORS = (
    "AWS Error SLOW_DOWN",
    "AWS Error SERVICE_UNAVAILABLE",
    "AWS Error INTERNAL_FAILURE",
    "AWS Error NETWORK_CONNECTION",
    "AWS Error UNKNOWN (HTTP status 500)",
    "AWS Error UNKNOWN (HTTP status 502)",
    "AWS Error UNKNOWN (HTTP status 503)",
    "AWS Error UNKNOWN (HTTP status 504)",
)
# Where a credential may come from, per scheme: environment variables (any one of the groups, all of
# its names set) and files.
_S3_ENV = (("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"), ("AWS_PROFILE",), ("AWS_WEB_IDENTITY_TOKEN_FILE",))
_S3_ENV += (("AWS_CONTAINER_CREDENTIALS_RELATIVE_URI",), ("AWS_CONTAINER_CREDENTIALS_FULL_URI",))
_GS_ENV = (("GOOGLE_APPLICATION_CREDENTIALS",),)
_AZ_ENV = (
    ("AZURE_STORAGE_ACCOUNT_KEY",),
    ("AZURE_CLIENT_ID", "AZURE_TENANT_ID"),
    ("AZURE_FEDERATED_TOKEN_FILE",),
)
_AZ_ENV += (("IDENTITY_ENDPOINT",), ("MSI_ENDPOINT",))


class StoreUnavailable(RuntimeError):
    """The object store kept refusing a request after every retry: the store is at fault, not the
    data, so the job fails (and can be run again) instead of rejecting the clip."""


def is_transient(err: BaseException) -> bool:
    """Whether ``err`` is the store refusing for a while (throttling, 5xx, a lost connection)."""
    text = str(err)
    return isinstance(err, StoreUnavailable) or any(marker in text for marker in TRANSIENT_ERRORS)


def s3_max_attempts() -> int:
    """``CONLA_S3_MAX_ATTEMPTS`` (attempts per request, the first included), default 10."""
    value = os.environ.get("CONLA_S3_MAX_ATTEMPTS")
    if value is None or value == "":
        return S3_MAX_ATTEMPTS
    try:
        attempts = int(value)
    except ValueError:
        attempts = 0
    if attempts < 1:
        raise ConfigError(f"CONLA_S3_MAX_ATTEMPTS: expected a whole number >= 1, got {value!r}")
    return attempts


def scheme(uri: str) -> str:
    """``s3://b/k`` -> ``s3``; a local path (or a Windows drive letter) -> ``""``."""
    head, sep, _ = uri.partition("://")
    return head.lower() if sep and len(head) > 1 else ""


def is_remote(uri: str | os.PathLike | None) -> bool:
    """Whether ``uri`` names an object store (anything with a scheme but ``file://``)."""
    return uri is not None and scheme(str(uri)) not in ("", "file")


def _credential_sources(kind: str) -> tuple[tuple[str, ...], ...]:
    return {"s3": _S3_ENV, "gs": _GS_ENV, "gcs": _GS_ENV}.get(kind, _AZ_ENV)


def _has_credentials(kind: str) -> bool:
    if os.environ.get("CONLA_STORAGE_ANONYMOUS") == "1":  # a public bucket
        return True
    if any(all(os.environ.get(name) for name in group) for group in _credential_sources(kind)):
        return True
    home = Path.home()
    if kind == "s3":
        files = [os.environ.get("AWS_SHARED_CREDENTIALS_FILE") or home / ".aws" / "credentials"]
    elif kind in ("gs", "gcs"):
        files = [home / ".config" / "gcloud" / "application_default_credentials.json"]
    else:
        files = []
    return any(Path(f).is_file() for f in files)


def check(uri: str | None, key: str) -> None:
    """Fail before any work when ``uri`` cannot be reached: a scheme no filesystem takes, or no
    credentials in the environment. Local paths pass (their own checks say what is missing)."""
    if not uri or not is_remote(uri):
        return
    kind = scheme(uri)
    if kind not in REMOTE_SCHEMES:
        raise ConfigError(
            f"{key}: {uri!r} has the scheme {kind}://, which conla cannot read; give a local path or an "
            "s3://, gs:// or abfs:// URI"
        )
    if not _has_credentials(kind):
        needed = " / ".join(" + ".join(group) for group in _credential_sources(kind)[:2])
        raise ConfigError(
            f"{key}: {uri!r} needs credentials for {kind}:// and the environment has none; set {needed} "
            "(credentials come from the environment, never from a config file)"
        )


def _s3_options() -> dict:
    # The AWS SDK's default request timeout (3 s, enforced as "less than 1 byte/s for 3 s") fails
    # listings on a busy server; these are generous enough for a loaded S3-compatible store.
    options = {"connect_timeout": 10.0, "request_timeout": 30.0}
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    if endpoint:
        scheme_, _, rest = endpoint.partition("://")
        options["endpoint_override"] = rest.rstrip("/") if rest else endpoint
        options["scheme"] = scheme_ if rest else "https"
    region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
    if region:
        options["region"] = region
    if os.environ.get("CONLA_STORAGE_ANONYMOUS") == "1":
        options["anonymous"] = True
    return options


class _S3FileSystem(pafs.S3FileSystem):
    """pyarrow's S3 filesystem with the retry strategy of :func:`s3_max_attempts`, kept when it is
    pickled to a Ray task (pyarrow's own pickling drops the retry strategy)."""

    def __init__(self, options: dict, max_attempts: int):
        super().__init__(retry_strategy=pafs.AwsStandardS3RetryStrategy(max_attempts=max_attempts), **options)
        self._options, self._max_attempts = options, max_attempts

    def __reduce__(self):
        return (_S3FileSystem, (self._options, self._max_attempts))


def resolve(uri: str | os.PathLike) -> tuple[pafs.FileSystem, str]:
    """The filesystem and the path within it. Local paths are made absolute."""
    text = str(uri)
    if not is_remote(text):
        if text.startswith("file://"):
            text = text[len("file://") :]
        return pafs.LocalFileSystem(), str(Path(text).expanduser().resolve())
    kind = scheme(text)
    if kind == "s3":
        bucket_key = text.split("://", 1)[1].strip("/")
        return _S3FileSystem(_s3_options(), s3_max_attempts()), bucket_key
    if kind not in REMOTE_SCHEMES:
        raise ConfigError(f"{text!r}: the scheme {kind}:// is not one conla reads (s3, gs, abfs)")
    fs, path = pafs.FileSystem.from_uri(text)
    return fs, path.rstrip("/")


def filesystem(uri: str | os.PathLike) -> pafs.FileSystem | None:
    """The filesystem to hand Ray Data (``filesystem=``) for ``uri``; None for a local path."""
    return resolve(uri)[0] if is_remote(uri) else None


def join(base: str | os.PathLike, *parts: str) -> str:
    """``join("s3://b/x", "pairs")`` -> ``s3://b/x/pairs``; a local path joins as a path."""
    base = str(base)
    if not is_remote(base):
        return str(Path(base, *parts))
    return "/".join([base.rstrip("/"), *(p.strip("/") for p in parts)])


def name(uri: str | os.PathLike) -> str:
    """The last part of a path or URI (``s3://b/runs/a/`` -> ``a``)."""
    return str(uri).rstrip("/").rsplit("/", 1)[-1]


def parent(uri: str | os.PathLike) -> str:
    uri = str(uri).rstrip("/")
    return uri.rsplit("/", 1)[0] if is_remote(uri) else str(Path(uri).parent)


def _info(uri: str | os.PathLike) -> pafs.FileInfo:
    fs, path = resolve(uri)
    return fs.get_file_info(path)


def exists(uri: str | os.PathLike) -> bool:
    return _info(uri).type != pafs.FileType.NotFound


def is_dir(uri: str | os.PathLike) -> bool:
    return _info(uri).type == pafs.FileType.Directory


def is_file(uri: str | os.PathLike) -> bool:
    return _info(uri).type == pafs.FileType.File


def size(uri: str | os.PathLike) -> int:
    info = _info(uri)
    if info.type != pafs.FileType.File:
        raise FileNotFoundError(f"{uri}: not found")
    return int(info.size)


def list_names(uri: str | os.PathLike) -> list[str]:
    """The names directly inside the folder ``uri`` (files and folders), sorted; [] when it is none."""
    fs, path = resolve(uri)
    infos = fs.get_file_info(pafs.FileSelector(path, allow_not_found=True))
    return sorted(i.base_name for i in infos)


def list_files(uri: str | os.PathLike, suffix: str = "", recursive: bool = False) -> list[str]:
    """The files in the folder ``uri`` ending in ``suffix``, as paths or URIs like ``uri``, sorted."""
    fs, path = resolve(uri)
    infos = fs.get_file_info(pafs.FileSelector(path, allow_not_found=True, recursive=recursive))
    rel = sorted(
        i.path[len(path) :].lstrip("/")
        for i in infos
        if i.type == pafs.FileType.File and i.base_name.endswith(suffix)
    )
    return [join(uri, r) for r in rel]


def read_bytes(uri: str | os.PathLike) -> bytes:
    """The file's bytes; FileNotFoundError when there is none (local or in an object store)."""
    fs, path = resolve(uri)
    try:
        with fs.open_input_stream(path) as f:
            return f.read()
    except FileNotFoundError:
        raise
    except OSError as err:
        if is_transient(err):
            raise unavailable(uri, err) from None
        if fs.get_file_info(path).type == pafs.FileType.NotFound:
            raise FileNotFoundError(f"{uri}: not found") from None
        raise


def unavailable(uri: str | os.PathLike, err: BaseException) -> StoreUnavailable:
    return StoreUnavailable(
        f"{uri}: the object store still refused after {s3_max_attempts()} attempts "
        f"({str(err).splitlines()[0][:200]}); run the job again later, or raise CONLA_S3_MAX_ATTEMPTS"
    )


def read_text(uri: str | os.PathLike, encoding: str = "utf-8") -> str:
    return read_bytes(uri).decode(encoding)


def write_bytes(uri: str | os.PathLike, data: bytes) -> None:
    fs, path = resolve(uri)
    if not is_remote(uri):
        fs.create_dir(str(Path(path).parent), recursive=True)
    with fs.open_output_stream(path) as f:
        f.write(data)


def write_whole(uri: str | os.PathLike, data: bytes) -> None:
    """Write a file that readers never see half-written: on a local disk through a temporary name
    beside it, then renamed; an object in a store appears only once its upload completes."""
    if is_remote(uri):
        write_bytes(uri, data)
        return
    target = Path(resolve(uri)[1])
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(f".{target.name}.{os.getpid()}.partial")
    partial.write_bytes(data)
    os.replace(partial, target)


def move_dir(src: str | os.PathLike, dest: str | os.PathLike) -> None:
    """Move the folder ``src`` to ``dest`` (which must not exist). On a local disk one rename; in an
    object store each object is copied and then deleted, so ``dest`` fills with whole objects."""
    fs, src_path = resolve(src)
    _, dest_path = resolve(dest)
    if not is_remote(src):
        os.replace(src_path, dest_path)
        return
    infos = fs.get_file_info(pafs.FileSelector(src_path, allow_not_found=True, recursive=True))
    for info in sorted(infos, key=lambda i: i.path):
        if info.type == pafs.FileType.File:
            fs.move(info.path, dest_path + info.path[len(src_path) :])
    delete(src)


def write_text(uri: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    write_bytes(uri, text.encode(encoding))


def open_input(uri: str | os.PathLike):
    """A seekable binary file for reading (pyarrow's, usable by ``pyarrow.parquet``)."""
    fs, path = resolve(uri)
    return fs.open_input_file(path)


def open_output(uri: str | os.PathLike):
    fs, path = resolve(uri)
    if not is_remote(uri):
        fs.create_dir(str(Path(path).parent), recursive=True)
    return fs.open_output_stream(path)


def makedirs(uri: str | os.PathLike) -> None:
    fs, path = resolve(uri)
    fs.create_dir(path, recursive=True)


def delete(uri: str | os.PathLike) -> None:
    """Remove a file or a folder (with everything in it); nothing when it is not there."""
    fs, path = resolve(uri)
    info = fs.get_file_info(path)
    if info.type == pafs.FileType.Directory:
        fs.delete_dir(path)
    elif info.type == pafs.FileType.File:
        fs.delete_file(path)


def upload_dir(local: str | os.PathLike, uri: str) -> None:
    """Copy the folder ``local`` into ``uri`` (files there of the same names are replaced)."""
    fs, path = resolve(uri)
    pafs.copy_files(str(Path(local).resolve()), path, destination_filesystem=fs)


def download_dir(uri: str, local: str | os.PathLike) -> Path:
    """Copy the folder (or file) ``uri`` to ``local``; the local path."""
    fs, path = resolve(uri)
    local = Path(local)
    if fs.get_file_info(path).type == pafs.FileType.File:
        local.mkdir(parents=True, exist_ok=True)
        target = local / name(uri)
        pafs.copy_files(path, str(target), source_filesystem=fs)
        return target
    local.mkdir(parents=True, exist_ok=True)
    pafs.copy_files(path, str(local.resolve()), source_filesystem=fs)
    return local


def cache_dir() -> Path:
    """Where remote inputs are brought to this machine (``CONLA_CACHE``, default ~/.cache/conla)."""
    return Path(os.environ.get("CONLA_CACHE") or Path.home() / ".cache" / "conla")


def local_copy(uri: str, what: str = "inputs") -> Path:
    """A local folder holding ``uri``'s files: the path itself when it is local, else a fresh copy in
    the cache (``<cache>/<what>/<bucket path>``), replaced on every call."""
    if not is_remote(uri):
        return Path(uri)
    target = cache_dir() / what / scheme(uri) / uri.split("://", 1)[1].strip("/")
    if target.exists():
        shutil.rmtree(target)
    return download_dir(uri, target)


def node_copy(uri: str, local: str | os.PathLike) -> Path:
    """``local``, a copy of ``uri`` that the driver made on its own node, on this node too: kept as it
    is where it exists, else downloaded to that same path. A lock file beside it makes the workers of
    one node download it once, and the copy appears whole or not at all (it is written beside and
    renamed into place)."""
    local = Path(local)
    if local.exists():
        return local
    local.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{local}.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            if not local.exists():
                part = Path(tempfile.mkdtemp(prefix=f".{local.name}.", dir=local.parent))
                try:
                    os.replace(download_dir(uri, part / "copy"), local)
                finally:
                    shutil.rmtree(part, ignore_errors=True)
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
    return local


def node_copies(fetched: dict[str, str] | None) -> None:
    """:func:`node_copy` of each ``local -> URI`` of ``fetched`` (``JobContext.fetched``): what a Ray
    worker or actor that loads the job's inputs runs first."""
    for local, uri in (fetched or {}).items():
        node_copy(uri, local)


def walk_files(uri: str | os.PathLike) -> Iterator[str]:
    """Every file under ``uri``, as paths or URIs like ``uri``."""
    yield from list_files(uri, recursive=True)
