"""The defect register: tunnels, inspections, defects, measurements (SQLAlchemy; SQLite by default).

A *defect* is a physical defect of a tunnel, kept across inspections; a *measurement* is what one
inspection measured of it (location, sizes, source image). Recording a new inspection matches its
defects to the defects known in the tunnel by type and location (chainage / ring distance within
``match_radius_m``) and gives each a status:

- ``new``: no known defect there;
- ``grown``: matched and longer (cracks) by more than ``growth_tol_mm``, or wider / larger area;
  the growth in mm (length) or m^2 (area) is stored;
- ``unchanged``: matched, within the tolerances;
- ``not_reobserved``: a known defect with no match this time, with the reason ``not covered`` (the
  place was not seen this time: the caller's ``covered(s, u)`` is False) or ``covered and absent``.

Any SQLAlchemy URL works (``sqlite:///register.sqlite``, ``postgresql://...``); a bare path means SQLite.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from tunnelreport.errors import BadInput

META = sa.MetaData()
TUNNELS = sa.Table(
    "tunnels", META,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("name", sa.String(200), nullable=False, unique=True),
)
INSPECTIONS = sa.Table(
    "inspections", META,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("tunnel_id", sa.Integer, sa.ForeignKey("tunnels.id"), nullable=False),
    sa.Column("flight", sa.String(1000), nullable=False),
    sa.Column("recorded_at", sa.String(40), nullable=False),
    sa.Column("s_lo_m", sa.Float), sa.Column("s_hi_m", sa.Float),
)
DEFECTS = sa.Table(
    "defects", META,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("tunnel_id", sa.Integer, sa.ForeignKey("tunnels.id"), nullable=False),
    sa.Column("kind", sa.String(40), nullable=False),
    sa.Column("chainage_m", sa.Float, nullable=False),
    sa.Column("ring_m", sa.Float, nullable=False),
    sa.Column("first_inspection_id", sa.Integer, sa.ForeignKey("inspections.id")),
    sa.Column("last_seen_inspection_id", sa.Integer, sa.ForeignKey("inspections.id")),
)
MEASUREMENTS = sa.Table(
    "measurements", META,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("defect_id", sa.Integer, sa.ForeignKey("defects.id"), nullable=False),
    sa.Column("inspection_id", sa.Integer, sa.ForeignKey("inspections.id"), nullable=False),
    sa.Column("status", sa.String(20), nullable=False),
    sa.Column("reason", sa.String(40)),
    sa.Column("chainage_m", sa.Float), sa.Column("ring_m", sa.Float),
    sa.Column("length_mm", sa.Float), sa.Column("width_mm", sa.Float), sa.Column("area_m2", sa.Float),
    sa.Column("growth_mm", sa.Float), sa.Column("growth_m2", sa.Float),
    sa.Column("severity", sa.String(40)), sa.Column("source_image", sa.String(300)),
)
STATUSES = ("new", "grown", "unchanged", "not_reobserved")


@dataclass(frozen=True)
class Observed:
    """One defect as measured by an inspection (the register's input)."""

    kind: str
    chainage_m: float
    ring_m: float
    length_mm: float | None = None
    width_mm: float | None = None
    area_m2: float | None = None
    severity: str = ""
    source_image: str = ""


@dataclass(frozen=True)
class Change:
    """The status of one defect after an inspection (see the module docstring)."""

    defect_id: int
    kind: str
    status: str
    chainage_m: float
    ring_m: float
    reason: str | None = None
    growth_mm: float | None = None
    growth_m2: float | None = None
    previous: dict[str, Any] | None = None
    current: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("defect_id", "kind", "status", "chainage_m", "ring_m", "reason",
                                              "growth_mm", "growth_m2", "previous", "current")}


def db_url(text: str | Path) -> str:
    """A SQLAlchemy URL from ``--db``: URLs pass through, a path becomes ``sqlite:///path``."""
    t = str(text)
    return t if "://" in t else f"sqlite:///{Path(t)}"


class Register:
    """A defect register on a SQLAlchemy engine; tables are created when missing."""

    def __init__(self, url: str | Path = "register.sqlite", match_radius_m: float = 0.3,
                 growth_tol_mm: float = 20.0, width_tol_mm: float = 0.2, area_tol_m2: float = 0.02) -> None:
        try:
            self.engine = sa.create_engine(db_url(url))
            META.create_all(self.engine)
        except Exception as e:  # noqa: BLE001 - any driver error is the user's URL or file
            raise BadInput(f"--db {url}: cannot open the register: {e}") from e
        self.match_radius_m = match_radius_m
        self.growth_tol_mm = growth_tol_mm
        self.width_tol_mm = width_tol_mm
        self.area_tol_m2 = area_tol_m2

    def _tunnel_id(self, conn: sa.Connection, name: str) -> int:
        row = conn.execute(sa.select(TUNNELS.c.id).where(TUNNELS.c.name == name)).first()
        if row is not None:
            return int(row[0])
        return int(conn.execute(TUNNELS.insert().values(name=name)).inserted_primary_key[0])

    def _latest(self, conn: sa.Connection, defect_id: int) -> dict[str, Any] | None:
        """The last measurement that saw the defect (status other than not_reobserved)."""
        m = MEASUREMENTS.c
        row = conn.execute(sa.select(MEASUREMENTS).where(m.defect_id == defect_id, m.status != "not_reobserved")
                           .order_by(m.inspection_id.desc(), m.id.desc())).mappings().first()
        return dict(row) if row is not None else None

    def record_inspection(self, tunnel: str, flight: str, observed: list[Observed],
                          covered: Callable[[float, float], bool] | None = None,
                          recorded_at: str | None = None) -> tuple[int, list[Change]]:
        """Add an inspection and its measurements; returns (inspection id, one Change per defect).

        ``covered(s, u)``: True when this inspection saw the lining at chainage s, ring u (None: all
        covered). Matching is greedy by distance, nearest pairs first, one-to-one, same kind only.
        """
        at = recorded_at or datetime.now(UTC).isoformat(timespec="seconds")
        changes: list[Change] = []
        with self.engine.begin() as conn:
            tid = self._tunnel_id(conn, tunnel)
            ss = [o.chainage_m for o in observed]
            iid = int(conn.execute(INSPECTIONS.insert().values(
                tunnel_id=tid, flight=str(flight), recorded_at=at, s_lo_m=min(ss) if ss else None,
                s_hi_m=max(ss) if ss else None)).inserted_primary_key[0])
            known = [dict(r) for r in conn.execute(sa.select(DEFECTS).where(DEFECTS.c.tunnel_id == tid))
                     .mappings()]
            pairs = []
            for i, o in enumerate(observed):
                for j, k in enumerate(known):
                    if k["kind"] != o.kind:
                        continue
                    dist = math.hypot(o.chainage_m - k["chainage_m"], o.ring_m - k["ring_m"])
                    if dist <= self.match_radius_m:
                        pairs.append((dist, i, j))
            pairs.sort()
            match_o: dict[int, int] = {}
            used_k: set[int] = set()
            for _, i, j in pairs:
                if i not in match_o and j not in used_k:
                    match_o[i] = j
                    used_k.add(j)
            for i, o in enumerate(observed):
                cur = {"length_mm": o.length_mm, "width_mm": o.width_mm, "area_m2": o.area_m2,
                       "severity": o.severity, "source_image": o.source_image}
                growth_mm = growth_m2 = None
                prev = None
                if i in match_o:
                    k = known[match_o[i]]
                    did = int(k["id"])
                    prev_row = self._latest(conn, did)
                    prev = {key: prev_row.get(key) for key in cur} if prev_row else None
                    status = "unchanged"
                    if prev_row is not None:
                        dl = (o.length_mm or 0.0) - (prev_row["length_mm"] or 0.0)
                        dw = (o.width_mm or 0.0) - (prev_row["width_mm"] or 0.0)
                        da = (o.area_m2 or 0.0) - (prev_row["area_m2"] or 0.0)
                        if o.kind == "crack" and (dl > self.growth_tol_mm or dw > self.width_tol_mm):
                            status, growth_mm = "grown", round(dl, 2)
                        elif o.kind != "crack" and da > self.area_tol_m2:
                            status, growth_m2 = "grown", round(da, 4)
                    conn.execute(DEFECTS.update().where(DEFECTS.c.id == did).values(last_seen_inspection_id=iid))
                else:
                    status = "new"
                    did = int(conn.execute(DEFECTS.insert().values(
                        tunnel_id=tid, kind=o.kind, chainage_m=o.chainage_m, ring_m=o.ring_m,
                        first_inspection_id=iid, last_seen_inspection_id=iid)).inserted_primary_key[0])
                conn.execute(MEASUREMENTS.insert().values(
                    defect_id=did, inspection_id=iid, status=status, chainage_m=o.chainage_m, ring_m=o.ring_m,
                    length_mm=o.length_mm, width_mm=o.width_mm, area_m2=o.area_m2, growth_mm=growth_mm,
                    growth_m2=growth_m2, severity=o.severity, source_image=o.source_image))
                changes.append(Change(did, o.kind, status, o.chainage_m, o.ring_m, None, growth_mm, growth_m2,
                                      prev, cur))
            for j, k in enumerate(known):
                if j in used_k:
                    continue
                s, u = float(k["chainage_m"]), float(k["ring_m"])
                seen = True if covered is None else bool(covered(s, u))
                reason = "covered and absent" if seen else "not covered"
                conn.execute(MEASUREMENTS.insert().values(defect_id=int(k["id"]), inspection_id=iid,
                                                          status="not_reobserved", reason=reason,
                                                          chainage_m=s, ring_m=u))
                prev_row = self._latest(conn, int(k["id"]))
                prev = ({key: prev_row.get(key) for key in ("length_mm", "width_mm", "area_m2", "severity")}
                        if prev_row else None)
                changes.append(Change(int(k["id"]), k["kind"], "not_reobserved", s, u, reason, previous=prev))
        return iid, changes

    def inspections(self, tunnel: str) -> list[dict[str, Any]]:
        with self.engine.connect() as conn:
            q = (sa.select(INSPECTIONS).join(TUNNELS, TUNNELS.c.id == INSPECTIONS.c.tunnel_id)
                 .where(TUNNELS.c.name == tunnel).order_by(INSPECTIONS.c.id))
            return [dict(r) for r in conn.execute(q).mappings()]

    def close(self) -> None:
        self.engine.dispose()


def coverage_lookup(chainage_m, ring_m, sensed, cell_m: float = 0.25) -> Callable[[float, float], bool]:
    """``covered(s, u)`` from a coverage table (replay ``result.coverage`` columns chainage_m, ring_m,
    sensed): True when a sensed voxel / cell lies within ``cell_m`` in both s and u."""
    import numpy as np

    s = np.asarray(chainage_m, float)
    u = np.asarray(ring_m, float)
    ok = np.asarray(sensed, bool) & np.isfinite(s) & np.isfinite(u)
    s, u = s[ok], u[ok]
    keys = set(zip(np.floor(s / cell_m).astype(int).tolist(), np.floor(u / cell_m).astype(int).tolist(),
                   strict=True))

    def covered(sq: float, uq: float) -> bool:
        i, j = math.floor(sq / cell_m), math.floor(uq / cell_m)
        return any((i + a, j + b) in keys for a in (-1, 0, 1) for b in (-1, 0, 1))

    return covered
