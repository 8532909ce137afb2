"""Train/test splits of NCLT sessions, shipped as data (DESIGN §7, §8).

A split file is JSON: `{"name": str, "train": [date, ...], "test": [date, ...]}` with dates
`YYYY-MM-DD`; other keys are allowed and ignored (files are stable: fields are added, never renamed).
Rules checked: name a non-empty string, train a non-empty list, test a list (may be empty, e.g. for a
map-building-only split), every date a valid calendar date, no date twice, no date in both lists.
Any violation is a ConfigError naming the file.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

from common.errors import ConfigError

#: The shipped split: the paper's training sessions, one test session per month it tests.
PAPER_SPLIT_PATH = Path(__file__).resolve().parent / "splits" / "paper.json"

_DATE_RE = re.compile(r"^\d{4}-\d{2}-\d{2}$")


@dataclass(frozen=True)
class Split:
    """A validated split: name, train and test dates (in file order), and the file it came from."""

    name: str
    train: tuple[str, ...]
    test: tuple[str, ...]
    source: Path | None = None

    def train_digest(self) -> str:
        """Hex SHA-256 (first 16 digits) of the sorted training dates: part of an artifact's world_id."""
        return hashlib.sha256(json.dumps(sorted(self.train)).encode()).hexdigest()[:16]

    def to_json(self) -> dict[str, object]:
        return {"name": self.name, "train": list(self.train), "test": list(self.test)}


def _dates(obj: dict[str, object], key: str, where: str, allow_empty: bool) -> tuple[str, ...]:
    if key not in obj:
        raise ConfigError(f"{where}: missing key {key!r} (expected a list of YYYY-MM-DD dates)")
    value = obj[key]
    if not isinstance(value, list):
        raise ConfigError(f"{where}: {key!r} must be a list of dates, found {type(value).__name__}")
    if not value and not allow_empty:
        raise ConfigError(f"{where}: {key!r} is empty (expected at least one session date)")
    out: list[str] = []
    for d in value:
        if not isinstance(d, str) or not _DATE_RE.match(d):
            raise ConfigError(f"{where}: {key!r} entry {d!r} is not a YYYY-MM-DD date string")
        try:
            datetime.date.fromisoformat(d)
        except ValueError as e:
            raise ConfigError(f"{where}: {key!r} entry {d!r} is not a calendar date ({e})") from e
        if d in out:
            raise ConfigError(f"{where}: {key!r} lists {d} twice")
        out.append(d)
    return tuple(out)


def parse_split(obj: object, where: str = "<split>") -> Split:
    """Validate an already-parsed split object; `where` names its source in errors."""
    if not isinstance(obj, dict):
        raise ConfigError(f"{where}: a split must be a JSON object, found {type(obj).__name__}")
    name = obj.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{where}: 'name' must be a non-empty string, found {name!r}")
    train = _dates(obj, "train", where, allow_empty=False)
    test = _dates(obj, "test", where, allow_empty=True)
    both = sorted(set(train) & set(test))
    if both:
        raise ConfigError(f"{where}: dates in both train and test: {', '.join(both)}")
    return Split(name=name, train=train, test=test, source=None)


def load_split(path: str | os.PathLike[str] | None = None) -> Split:
    """Load and validate a split file; None loads the shipped paper split. ConfigError naming the file."""
    p = Path(path) if path is not None else PAPER_SPLIT_PATH
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{p}: cannot read split file: {e.strerror or e}") from e
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{p}: not valid JSON: {e}") from e
    s = parse_split(obj, where=str(p))
    return Split(name=s.name, train=s.train, test=s.test, source=p)


def paper_split() -> Split:
    """The shipped paper split (DESIGN §7)."""
    return load_split(None)


def world_id(root: str | os.PathLike[str], split: Split) -> str:
    """DESIGN §3: an artifact's world — the dataset root's folder name and a hash of the training
    split, e.g. `nclt:3f1c0a9e2b4d5c6f`. NDT maps, GP models and recordings carry it; a service
    refuses an artifact of another world."""
    return f"{Path(root).resolve().name}:{split.train_digest()}"
