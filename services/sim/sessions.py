"""The simulated sessions: NCLT dates of the shipped split and what each date looks like.

A session's date sets the campus's state (Ann Arbor, Michigan): foliage on deciduous trees (bare
Dec-Apr, leafing out in May, full in summer, falling from mid-October), snow on the lawns in winter,
how many cars are parked (weekends and the summer break are emptier), which construction sites are
active, and whether a test session may drive path segments that no training session drove.
"""

from __future__ import annotations

import datetime
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from common.errors import ConfigError
from common.splits import paper_split

Role = Literal["train", "test"]


@dataclass(frozen=True)
class SessionSpec:
    """One session date and the campus state on that day (all derived from the date)."""

    date: str  # YYYY-MM-DD
    role: Role
    day_of_year: int  # 1..366
    weekday: int  # Monday = 0
    foliage: float  # 0 bare .. 1 full leaves
    snow: bool  # lawns under snow
    car_occupancy: float  # chance a parking slot is taken
    new_segments: bool  # may drive held-out path edges

    @property
    def ordinal(self) -> int:
        return datetime.date.fromisoformat(self.date).toordinal()

    @property
    def date_key(self) -> int:
        """YYYYMMDD as an int: the session's key in random streams (subset-invariant)."""
        return int(self.date.replace("-", ""))


def split_roles() -> dict[str, Role]:
    """date -> role for the 16 sessions of the shipped paper split (common/splits/paper.json)."""
    s = paper_split()
    roles: dict[str, Role] = {d: "train" for d in s.train}
    roles.update({d: "test" for d in s.test})
    return roles


def foliage_level(day_of_year: float) -> float:
    """Leaf cover 0..1 of deciduous trees: logistic leaf-out around May 5, leaf fall around Oct 25."""
    out = 1.0 / (1.0 + np.exp(-(day_of_year - 126.0) / 6.0))
    fall = 1.0 / (1.0 + np.exp((day_of_year - 298.0) / 7.0))
    return float(np.clip(out * fall, 0.0, 1.0))


def has_snow(date: datetime.date) -> bool:
    """Lawns under snow: January to mid-March and from December (winter 2012 had little snow in
    the autumn, so November is bare)."""
    return date.month in (1, 2, 12) or (date.month == 3 and date.day < 15)


def car_occupancy(date: datetime.date) -> float:
    """Share of parking slots taken: weekdays in term, emptier weekends and summer break."""
    p = 0.35 if date.weekday() >= 5 else 0.8
    if date.month in (5, 6, 7, 8):
        p *= 0.65
    if date.month == 12 and date.day > 15:
        p *= 0.5
    return p


def make_spec(date: str, role: Role, new_segments_from: str) -> SessionSpec:
    d = datetime.date.fromisoformat(date)
    doy = d.timetuple().tm_yday
    new = role == "test" and date >= new_segments_from
    return SessionSpec(date=date, role=role, day_of_year=doy, weekday=d.weekday(),
                       foliage=foliage_level(doy), snow=has_snow(d), car_occupancy=car_occupancy(d),
                       new_segments=new)


def all_specs(new_segments_from: str = "2012-06-01") -> list[SessionSpec]:
    """The 16 sessions of the split, in date order."""
    roles = split_roles()
    return [make_spec(d, roles[d], new_segments_from) for d in sorted(roles)]


def select_dates(requested: Sequence[str] | None) -> list[str]:
    """Validate `--sessions`: None -> all 16 dates; else each must be a date of the split."""
    roles = split_roles()
    if requested is None:
        return sorted(roles)
    unknown = [d for d in requested if d not in roles]
    if unknown:
        raise ConfigError(f"sessions: {', '.join(unknown)} not in the split (expected some of "
                          f"{', '.join(sorted(roles))})")
    return sorted(set(requested))
