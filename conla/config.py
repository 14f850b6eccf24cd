"""Typed configs: dataclasses loaded from YAML, with named presets and dotted ``key=value`` overrides.

Any dataclass is a config section (:func:`build` makes one from a mapping); :class:`Section` is the
base of those that have nothing else to inherit. Unknown keys and values of the wrong type are
rejected with a :class:`ConfigError` that names the key and says how to fix it; sections check their
own values in ``validate()`` (called from ``__post_init__``). The resolved config is what gets saved
next to every output and logged to MLflow.

Presets are named values of a section: ``PRESETS: ClassVar[dict[str, dict]]`` on its dataclass,
chosen with ``preset: NAME`` in the section's mapping, at any level (``preset=lapa`` for the whole
stage-1 config, ``model.preset=paper`` for its model). Precedence, lowest first: the dataclass
defaults, the preset's values, the YAML file, the command-line overrides; the YAML file and the
overrides are merged first, so a ``preset`` given on the command line replaces the file's, and every
key the file or the command line gives wins over the preset, whichever of them names it. A section
with a ``preset`` field keeps the name (it is saved, and reloading the saved values gives the same
config); a preset of an outer section may set an inner section's keys, and those win over the
inner section's own preset.

Where sections live: a section that jobs of several packages share (output, tracking, Ray,
``init.from``) is defined here; a section only one package's jobs use is defined in that package's
config module (``conla/train/config.py`` for ``conla stage1``, ``conla/train/policy_config.py`` for
stages 2 and 3 and ``conla/train/config.py`` for ``conla label-latents`` too, ``conla/eval/config.py``,
``conla/data/config.py``, ``conla/tune/config.py``, ``conla/serve/config.py``); the pipeline, a module
of its own, keeps its sections beside it in ``conla/pipeline.py``. A model's own config dataclass
(``conla.models.lam.LAMConfig``) is a section as it is: models do not import this module.
"""

from __future__ import annotations

import dataclasses
import difflib
import keyword
import re
import types
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

C = TypeVar("C", bound="Section")


class UserError(ValueError):
    """A mistake in what the user gave (config, paths, data files): the CLI prints the message, no traceback."""


class ConfigError(UserError):
    """A config value or key a user gave is wrong. The message says which and how to fix it."""


@dataclasses.dataclass
class Section:
    """Base of a config section. Subclasses override :meth:`validate` and raise ``ValueError``
    with a message that says what is allowed; the loader prefixes it with the key's dotted path.
    ``PRESETS`` names values of the section (see the module docstring)."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check values; raise ValueError('<field>: <what is wrong>; <how to fix it>')."""

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


# ----------------------------------------------------------------------------- building from dicts


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if _is_union(tp):
        return " | ".join(_type_name(a) for a in get_args(tp))
    if tp is type(None):
        return "null"
    if get_origin(tp) in (list, Sequence):
        return f"list of {_type_name(get_args(tp)[0])}"
    if get_origin(tp) in (dict, Mapping):
        return f"mapping of {_type_name(get_args(tp)[1])}"
    return getattr(tp, "__name__", str(tp))


def _is_union(tp: Any) -> bool:
    return get_origin(tp) is Union or isinstance(tp, types.UnionType)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Return ``value`` as type ``tp`` or raise ConfigError naming ``key``."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if _is_union(tp):
        options = get_args(tp)
        if value is None and type(None) in options:
            return None
        others = [o for o in options if o is not type(None)]
        if len(others) == 1 and isinstance(others[0], type) and dataclasses.is_dataclass(others[0]):
            return _coerce(value, others[0], key)  # an optional section: its own error names the key
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(value, option, key)
            except ConfigError as err:
                errors.append(str(err))
        # `int | Literal["all"]` given "al": point at the word that was meant, as a plain Literal does.
        words = [str(c) for o in options if get_origin(o) is Literal for c in get_args(o)]
        hint = difflib.get_close_matches(str(value), words, n=1) if isinstance(value, str) else []
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}{extra}")
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            hint = difflib.get_close_matches(str(value), [str(c) for c in choices], n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise ConfigError(
                f"{key}: must be one of {', '.join(repr(c) for c in choices)}, got {value!r}{extra}"
            )
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping of {tp.__name__} fields, got {value!r}")
        return build(tp, value, prefix=key)
    if origin in (list, Sequence):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r} (write it as [a, b] or a YAML list)")
        (item,) = get_args(tp)
        return [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        _, item = get_args(tp)
        return {str(k): _coerce(v, item, f"{key}.{k}") for k, v in value.items()}
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            # YAML 1.1 (PyYAML) reads 1e-4 and 3e+30 as strings: numbers without a dot.
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, int | float) and not isinstance(value, bool):
            return str(value)
        raise ConfigError(f"{key}: expected a string, got {value!r}")
    raise TypeError(f"unsupported config field type {tp!r} at {key}")  # a programming error, not a user's


def build(cls: type[C], data: Mapping[str, Any], prefix: str = "") -> C:
    """Construct section ``cls`` (any dataclass) from a (nested) mapping, checking keys and types;
    ``preset: NAME`` in the mapping puts ``cls.PRESETS[NAME]`` under the given keys."""
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    data = with_preset(cls, data, prefix)
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else str(name)
        name = f"{name}_" if keyword.iskeyword(str(name)) else name  # `init.from` -> field from_
        if name not in fields:
            close = difflib.get_close_matches(str(name), list(fields), n=1)
            hint = f"did you mean {(prefix + '.' if prefix else '') + close[0]!r}? " if close else ""
            raise ConfigError(f"unknown key {key!r}: {hint}valid keys here are {', '.join(sorted(fields))}")
        kwargs[name] = _coerce(value, hints[name], key)
    try:
        return cls(**kwargs)
    except ValueError as err:
        if isinstance(err, ConfigError):
            raise
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"{where}{err}") from None


def _accepts_none(tp: Any) -> bool:
    return tp is None or tp is Any or (_is_union(tp) and type(None) in get_args(tp))


def with_preset(cls: type, data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``data`` merged over the values of the preset it names (``preset: NAME``, null for none).

    The ``preset`` key stays when ``cls`` has a ``preset`` field; its type (a ``Literal`` of the
    names) checks the name, so a bad one reads like any other bad value of that key."""
    data = dict(data)
    has_field = any(f.name == "preset" for f in dataclasses.fields(cls))
    name = data.get("preset") if has_field else data.pop("preset", None)
    if name is None:
        return data
    if has_field:
        # Configs saved before a section's fields were its own wrote ``null`` for "the preset's
        # value" (``model.image_size: null``); they still load, to the same values.
        hints = get_type_hints(cls)
        data = {k: v for k, v in data.items() if v is not None or _accepts_none(hints.get(k))}
    key = f"{prefix}.preset" if prefix else "preset"
    presets: dict[str, dict[str, Any]] = getattr(cls, "PRESETS", {})
    if has_field:
        _coerce(name, get_type_hints(cls)["preset"], key)
    if name not in presets:
        known = ", ".join(sorted(presets)) or "none"
        where = f"{key}: " if prefix else ""
        raise ConfigError(f"{where}unknown preset {name!r} for {cls.__name__}; known presets: {known}")
    return deep_merge(presets[name], data)


# ----------------------------------------------------------------------------- merging and overrides


def deep_merge(base: dict[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """Recursively merge ``update`` into a copy of ``base`` (mappings merge, everything else replaces)."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def parse_overrides(overrides: Sequence[str]) -> dict[str, Any]:
    """``["a.b=3", "c=[1, 2]"]`` -> ``{"a": {"b": 3}, "c": [1, 2]}``; values are parsed as YAML."""
    tree: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not key=value (example: pairs.size=128)")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key or any(not part for part in key.split(".")):
            raise ConfigError(f"override {item!r} has an empty key (example: pairs.size=128)")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError:
            value = raw
        node = tree
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r} conflicts with an earlier override of {part!r}")
        node[parts[-1]] = value
    return tree


def read_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(
            f"config file {str(path)!r} does not exist (pass -c with a YAML file, e.g. configs/local/prepare.yaml)"
        )
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {err}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(path)!r} must hold a mapping of keys, got {type(data).__name__}")
    return data


def load_config(cls: type[C], path: str | Path | None = None, overrides: Sequence[str] = ()) -> C:
    """Defaults < preset < YAML file < overrides, then type-check and validate."""
    file_data = read_yaml(path) if path is not None else {}
    return build(cls, deep_merge(file_data, parse_overrides(overrides)))


# ----------------------------------------------------------------------------- output


def to_dict(cfg: Section) -> dict[str, Any]:
    """Plain nested dict with the user's key names (field ``from_`` is written as ``from``)."""

    def rename(node: Any) -> Any:
        if isinstance(node, dict):
            return {
                (k[:-1] if k.endswith("_") and keyword.iskeyword(k[:-1]) else k): rename(v)
                for k, v in node.items()
            }
        return node

    return rename(dataclasses.asdict(cfg))


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (for MLflow params)."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping) and value:
            flat.update(flatten(value, name))
        else:
            flat[name] = value
    return flat


# Keys whose values are never written or logged (a word of the key's name: ``hf_token``, not
# ``num_tokens``), and the user:password@ part of any URI.
SECRET_WORDS = frozenset({"password", "passwd", "secret", "token", "credential", "credentials", "apikey"})
_URI_USERINFO = re.compile(r"(?P<scheme>\b[a-zA-Z][a-zA-Z0-9+.-]*://)[^/@\s]+@")
REDACTED = "***"


def redact(text: str) -> str:
    """``http://user:pw@host/x`` -> ``http://***@host/x``: no credential of a URI is shown or saved."""
    return _URI_USERINFO.sub(lambda m: f"{m['scheme']}{REDACTED}@", text)


def is_secret_key(key: str) -> bool:
    """``tracking.api_key``, ``hf_token``, ``password`` are; ``model.num_tokens`` is not."""
    name = str(key).rsplit(".", 1)[-1].lower().replace("api_key", "apikey")
    return bool(SECRET_WORDS & set(re.split(r"[^a-z0-9]+", name)))


def redacted(node: Any) -> Any:
    """A copy of a nested config dict with URI credentials and secret-looking keys' text masked
    (a flag or a number is no credential: ``model.token_positions: true`` is shown)."""
    if isinstance(node, Mapping):
        return {
            k: REDACTED if is_secret_key(k) and isinstance(v, str) and v else redacted(v)
            for k, v in node.items()
        }
    if isinstance(node, list | tuple):
        return [redacted(v) for v in node]
    return redact(node) if isinstance(node, str) else node


def dump_yaml(cfg: Section) -> str:
    """The resolved config as YAML, as saved and logged: credentials masked (see :func:`redacted`)."""
    return yaml.safe_dump(redacted(to_dict(cfg)), sort_keys=False)


def save_config(cfg: Section, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dump_yaml(cfg), encoding="utf-8")
    return path


# ----------------------------------------------------------------------------- sections shared by every job


@dataclasses.dataclass
class OutputConfig(Section):
    dir: str = (
        "outputs/run"  # where the job writes; relative paths are resolved against the working directory
    )
    overwrite: bool = True  # replace this job's earlier outputs in ``dir`` (False: refuse to)

    def validate(self) -> None:
        if not self.dir.strip():
            raise ValueError("dir: must not be empty; give a folder such as outputs/prepare")
        if "://" in self.dir and not self.dir.startswith("file://"):
            return  # an object-store URI: conla.storage.check looks at it before any work
        existing = next((p for p in (Path(self.dir), *Path(self.dir).parents) if p.exists()), None)
        if existing is not None and not existing.is_dir():
            raise ValueError(f"dir: {str(existing)!r} is a file, not a folder; give a folder")


@dataclasses.dataclass
class InitConfig(Section):
    """Where a job's model starts from: ``init.from`` ("from" is a keyword, so the field is ``from_``)."""

    from_: str | None = None


@dataclasses.dataclass
class TrackingConfig(Section):
    enabled: bool = True
    # MLflow tracking URI. MLFLOW_TRACKING_URI wins when set; None means sqlite:///<cwd>/mlflow.db.
    uri: str | None = None
    experiment: str = "conla"
    # Where a new experiment keeps its artifacts: a folder or an object-store URI (s3://bucket/mlflow),
    # with the store's endpoint and credentials from the environment (AWS_ENDPOINT_URL, ...). None:
    # the tracking store's default. An experiment that exists already keeps the location it has.
    artifact_location: str | None = None
    run_name: str | None = None  # None: the job name and the output folder's name (stable, so reruns match)
    # The training stages log their export as an MLflow model (conla.models.mlflow_models) ...
    log_model: bool = True
    # ... and register it under this name; None: conla-lam (stage 1), conla-policy (stages 2, 3);
    # "": logged, not registered.
    registered_model: str | None = None

    def validate(self) -> None:
        if not self.experiment.strip():
            raise ValueError("experiment: must not be empty")
        name = self.registered_model
        if name and (name != name.strip() or any(c in name for c in "/:@")):
            raise ValueError(
                f"registered_model: a registered model name without '/', ':' or '@' and no surrounding spaces, got {name!r}"
            )


@dataclasses.dataclass
class RayConfig(Section):
    # None: connect to RAY_ADDRESS when it is set (ray job submit), else start a local cluster.
    address: str | None = None
    num_cpus: int | None = None  # logical CPUs of a local cluster started by the job (None: all cores)

    def validate(self) -> None:
        if self.num_cpus is not None and self.num_cpus < 1:
            raise ValueError(f"num_cpus: must be >= 1 or null, got {self.num_cpus}")


__all__ = [
    "UserError",
    "InitConfig",
    "OutputConfig",
    "RayConfig",
    "TrackingConfig",
    "ConfigError",
    "Section",
    "build",
    "deep_merge",
    "dump_yaml",
    "flatten",
    "is_secret_key",
    "load_config",
    "parse_overrides",
    "read_yaml",
    "redact",
    "redacted",
    "save_config",
    "to_dict",
    "with_preset",
]
