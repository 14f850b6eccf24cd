"""Instruction text for the action-class labeler: normalization, and the manually constructed
direction dictionary (``directions.yaml``: phrase -> canonical direction) with its phrase table."""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

NO_DIRECTION = "none"
DIRECTIONS_RESOURCE = "directions.yaml"
ARTICLES = frozenset({"the", "a", "an"})
_APOSTROPHES = re.compile(r"['\u2019\u2018`\u00b4]")
_NON_ALNUM = re.compile(r"[^a-z0-9]+")
_CANONICAL = re.compile(r"^[a-z0-9][a-z0-9 _-]*$")


def normalize(text: str) -> str:
    """Lowercase, keep ASCII letters/digits and single spaces ("Pick-up the CUP!" -> "pick up the cup").

    Compatibility characters are decomposed and diacritics dropped first ("ﬂip" -> "flip",
    "purée" -> "puree"); every other non-ASCII character is stripped ("把杯子放在桌子上" -> "").
    """
    if not isinstance(text, str):
        return ""
    if not text.isascii():
        text = "".join(c for c in unicodedata.normalize("NFKD", text) if not unicodedata.combining(c))
    text = _APOSTROPHES.sub("", text.lower())
    return _NON_ALNUM.sub(" ", text).strip()


def load_directions(path: str | Path | None = None) -> dict[str, str]:
    """Load a phrase -> canonical-direction dictionary (default: the packaged ``directions.yaml``).

    Keys are normalized with :func:`normalize`; values are lowercased. ``"none"`` marks a
    non-directional phrase. Raises ``ValueError`` naming the file for malformed content.
    """
    if path is None:
        source = f"conla/data/{DIRECTIONS_RESOURCE} (packaged)"
        text = resources.files("conla.data").joinpath(DIRECTIONS_RESOURCE).read_text(encoding="utf-8")
    else:
        source = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise FileNotFoundError(f"direction dictionary not found: {source}") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ValueError(f"cannot read direction dictionary {source}: {e}") from e
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ValueError(f"direction dictionary {source} is not valid YAML: {e}") from e
    return check_directions(data, source)


def check_directions(data: Any, source: str) -> dict[str, str]:
    """Validate and normalize a phrase -> direction mapping; errors name ``source``."""
    if not isinstance(data, Mapping) or not data:
        raise ValueError(
            f"direction dictionary {source} must be a non-empty YAML mapping of phrase -> direction, "
            f"got {type(data).__name__}"
        )
    out: dict[str, str] = {}
    for key, value in data.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(
                f"direction dictionary {source}: entry {key!r}: {value!r} must map a string to a string "
                '(quote YAML 1.1 booleans such as "on" and "off")'
            )
        phrase = normalize(key)
        canonical = value.strip().lower()
        if not phrase:
            raise ValueError(f"direction dictionary {source}: phrase {key!r} has no ASCII letters or digits")
        if not _CANONICAL.match(canonical):
            raise ValueError(
                f"direction dictionary {source}: direction {value!r} for {key!r} must be lowercase "
                "letters, digits, spaces, '-' or '_' (and no '/')"
            )
        if phrase in out and out[phrase] != canonical:
            raise ValueError(
                f"direction dictionary {source}: phrase {phrase!r} maps to both {out[phrase]!r} and {canonical!r}"
            )
        out[phrase] = canonical
    return out


def compile_phrases(directions: Mapping[str, str]) -> tuple[dict[tuple[str, ...], str], int, frozenset[str]]:
    """Phrase table keyed by word tuples without articles; longest phrase length; direction words."""
    table: dict[tuple[str, ...], str] = {}
    for phrase, canonical in directions.items():
        words = tuple(w for w in normalize(phrase).split() if w not in ARTICLES)
        if not words:
            raise ValueError(f"direction phrase {phrase!r} has no words besides articles")
        if words in table and table[words] != canonical:
            raise ValueError(
                f"direction phrases collide once articles are ignored: {' '.join(words)!r} maps to "
                f"{table[words]!r} and {canonical!r}"
            )
        table[words] = canonical
    longest = max((len(k) for k in table), default=0)
    words = frozenset(w for k, v in table.items() if v != NO_DIRECTION for w in k)
    return table, longest, words
