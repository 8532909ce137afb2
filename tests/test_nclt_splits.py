"""Split files: the shipped paper split (DESIGN §7) and validation errors naming the file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.errors import ConfigError
from common.splits import PAPER_SPLIT_PATH, load_split, paper_split, parse_split


def test_shipped_paper_split_matches_design() -> None:
    s = paper_split()
    assert s.name == "paper" and s.source == PAPER_SPLIT_PATH
    assert s.train == ("2012-01-08", "2012-01-15", "2012-01-22", "2012-02-02", "2012-02-04", "2012-02-05",
                       "2012-03-31", "2012-09-28")
    assert s.test == ("2012-02-12", "2012-04-29", "2012-05-11", "2012-06-15", "2012-08-20", "2012-10-28",
                      "2012-11-16", "2012-12-01")
    assert load_split() == s
    assert len(s.train_digest()) == 16 and s.train_digest() != parse_split(
        {"name": "x", "train": ["2012-01-08"], "test": []}).train_digest()


def test_custom_split_roundtrip_and_extra_keys(tmp_path: Path) -> None:
    p = tmp_path / "mine.json"
    p.write_text(json.dumps({"name": "tiny", "train": ["2012-01-08"], "test": [], "note": "sim"}))
    s = load_split(p)
    assert s.train == ("2012-01-08",) and s.test == () and s.source == p
    assert s.to_json() == {"name": "tiny", "train": ["2012-01-08"], "test": []}


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("{not json", "not valid JSON"),
        ('["2012-01-08"]', "JSON object"),
        ('{"train": ["2012-01-08"], "test": []}', "'name'"),
        ('{"name": "x", "test": []}', "missing key 'train'"),
        ('{"name": "x", "train": [], "test": []}', "'train' is empty"),
        ('{"name": "x", "train": "2012-01-08", "test": []}', "must be a list"),
        ('{"name": "x", "train": ["2012-1-8"], "test": []}', "YYYY-MM-DD"),
        ('{"name": "x", "train": ["2012-02-30"], "test": []}', "calendar date"),
        ('{"name": "x", "train": ["2012-01-08", "2012-01-08"], "test": []}', "twice"),
        ('{"name": "x", "train": ["2012-01-08"], "test": ["2012-01-08"]}', "both train and test"),
    ],
)
def test_bad_split_is_config_error_naming_the_file(tmp_path: Path, text: str, needle: str) -> None:
    p = tmp_path / "bad_split.json"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_split(p)
    assert "bad_split.json" in str(e.value) and needle in str(e.value)


def test_missing_split_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.json"):
        load_split(tmp_path / "nope.json")


def test_world_id_names_the_root_and_the_training_split(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from common.splits import Split, paper_split, world_id

    a = world_id(tmp_path / "campus", paper_split())
    assert a.startswith("campus:") and len(a.split(":")[1]) == 16
    # the order of training dates does not matter; another training set does
    shuffled = Split("x", tuple(reversed(paper_split().train)), ())
    assert world_id(tmp_path / "campus", shuffled) == a
    other = Split("y", paper_split().train[:-1], ())
    assert world_id(tmp_path / "campus", other) != a
    assert world_id(tmp_path / "elsewhere", paper_split()) != a
