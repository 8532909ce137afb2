"""The attempt journal of `hyloc evaluate localisation`: every finished attempt appended to
OUT/attempts.partial.jsonl as it completes, so a run of hours that is interrupted (a reboot, a time limit,
Ctrl-C) resumes with `--resume` instead of starting over.

Line 1 is the header {"journal": 1, "fingerprint": F}: F is the SHA-256 of everything that decides the
outcomes (the evaluate config without workers/out/progress/resume, the world, the map's and model's bytes), so
a journal of another run — other attempts, another filter, a retrained model — is refused rather than
mixed in. Each further line is {"task": K, "spec": [index, method], "outcome": {...}}: task K of the run's
task list. A line cut short by the interruption (the last one) is dropped and its attempt runs again;
outcomes do not depend on which worker ran them or when, so a resumed table equals an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

from common.errors import ConfigError
from services.evaluate.attempt import AttemptSpec, Outcome

JOURNAL_NAME = "attempts.partial.jsonl"
JOURNAL_VERSION = 1
#: config keys that say how the run is carried out, not what it computes
RUN_ONLY_KEYS = ("workers", "out", "progress", "resume", "budget_minutes")


def file_digest(path: str | Path | None) -> str | None:
    """SHA-256 of a file's bytes (None for no file)."""
    if path is None:
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fingerprint(config: dict[str, Any], world: str, map_path: str, model_path: str | None) -> str:
    """The identity of a run's outcomes: config (RUN_ONLY_KEYS dropped), world, map and model bytes."""
    what = {k: v for k, v in config.items() if k not in RUN_ONLY_KEYS}
    doc = {"config": what, "world": world, "map": file_digest(map_path), "model": file_digest(model_path)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _key(spec: AttemptSpec) -> list[Any]:
    return [spec.index, spec.method]


def load_journal(path: Path, fp: str, tasks: list[AttemptSpec]) -> dict[int, Outcome]:
    """The finished attempts of an earlier run of the same fingerprint, by task number. A journal of another
    run (or another format) is a ConfigError naming the file; a torn last line is dropped."""
    lines = path.read_text().splitlines()
    if not lines:
        return {}
    try:
        head = json.loads(lines[0])
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not an attempt journal (line 1: {e})") from e
    if not isinstance(head, dict) or head.get("journal") != JOURNAL_VERSION:
        raise ConfigError(f"{path}: not an attempt journal of version {JOURNAL_VERSION} (line 1: {lines[0][:80]!r})")
    if head.get("fingerprint") != fp:
        raise ConfigError(f"{path}: the journal is of another run (fingerprint {str(head.get('fingerprint'))[:12]}, "
                          f"this run {fp[:12]}: config, map or model differ); drop --resume to start over")
    done: dict[int, Outcome] = {}
    for n, line in enumerate(lines[1:], start=2):
        try:
            rec = json.loads(line)
            k = int(rec["task"])
            if not 0 <= k < len(tasks) or rec["spec"] != _key(tasks[k]):
                raise ConfigError(f"{path}:{n}: task {k} is {rec['spec']}, this run's is "
                                  f"{_key(tasks[k]) if 0 <= k < len(tasks) else 'none'}")
            done[k] = Outcome(**rec["outcome"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            if n == len(lines):  # the line the interruption cut short
                break
            raise ConfigError(f"{path}:{n}: a damaged journal line ({type(e).__name__}: {e})") from e
    return done


class Journal:
    """Appends finished attempts to OUT/attempts.partial.jsonl (flushed per line: a kill loses none)."""

    def __init__(self, path: Path, fp: str, tasks: list[AttemptSpec], done: dict[int, Outcome]) -> None:
        self.path, self.tasks = path, tasks
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[str] = path.open("w")  # rewritten whole: drops a torn last line for good
        self._write({"journal": JOURNAL_VERSION, "fingerprint": fp})
        for k in sorted(done):
            self.add(k, done[k])

    def _write(self, rec: dict[str, Any]) -> None:
        self._f.write(json.dumps(rec) + "\n")
        self._f.flush()

    def add(self, k: int, out: Outcome) -> None:
        self._write({"task": k, "spec": _key(self.tasks[k]), "outcome": out.as_json()})

    def close(self, *, remove: bool) -> None:
        self._f.close()
        if remove:
            self.path.unlink()


def open_journal(out_dir: Path, fp: str, tasks: list[AttemptSpec], resume: bool) -> tuple[Journal, dict[int, Outcome]]:
    """The run's journal and, with resume, the attempts an earlier run of the same fingerprint finished."""
    path = out_dir / JOURNAL_NAME
    done = load_journal(path, fp, tasks) if resume and path.exists() else {}
    return Journal(path, fp, tasks, done), done


def remaining(tasks: Iterable[AttemptSpec], done: dict[int, Outcome]) -> list[int]:
    """Task numbers still to run."""
    return [k for k, _ in enumerate(tasks) if k not in done]
