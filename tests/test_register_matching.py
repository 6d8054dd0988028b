"""The defect register on hand-made inspections: new, grown, unchanged, not re-observed (both reasons)."""

from __future__ import annotations

import sqlalchemy as sa

from tunnelreport.defects.register import DEFECTS, MEASUREMENTS, Observed, Register, coverage_lookup, db_url


def test_second_inspection_is_matched_by_location(tmp_path):
    reg = Register(tmp_path / "register.sqlite")
    first = [
        Observed("crack", 10.0, 3.0, length_mm=500.0, width_mm=0.5),      # will grow
        Observed("crack", 20.0, 4.0, length_mm=300.0, width_mm=0.3),      # unchanged
        Observed("crack", 30.0, 2.0, length_mm=200.0, width_mm=0.2),      # covered, gone
        Observed("water_inlet", 40.0, 5.0, area_m2=0.10),                 # not covered next time
        Observed("water_inlet", 12.0, 3.0, area_m2=0.05),                 # grows in area
    ]
    _, ch1 = reg.record_inspection("T1", "a.mcap", first)
    assert [c.status for c in ch1] == ["new"] * 5
    second = [
        Observed("crack", 10.1, 3.05, length_mm=620.0, width_mm=0.5),     # +120 mm
        Observed("crack", 19.95, 4.0, length_mm=305.0, width_mm=0.3),     # within the tolerance
        Observed("crack", 50.0, 1.0, length_mm=100.0, width_mm=0.1),      # new
        Observed("water_inlet", 12.05, 3.0, area_m2=0.12),
    ]

    def covered(s, u):
        return s < 35.0  # the second flight stopped at chainage 35

    _, ch2 = reg.record_inspection("T1", "b.mcap", second, covered)
    by = {(c.kind, round(c.chainage_m)): c for c in ch2}
    assert by[("crack", 10)].status == "grown" and by[("crack", 10)].growth_mm == 120.0
    assert by[("crack", 20)].status == "unchanged"
    assert by[("crack", 50)].status == "new"
    assert by[("water_inlet", 12)].status == "grown" and abs(by[("water_inlet", 12)].growth_m2 - 0.07) < 1e-9
    assert by[("crack", 30)].status == "not_reobserved" and by[("crack", 30)].reason == "covered and absent"
    assert by[("water_inlet", 40)].status == "not_reobserved" and by[("water_inlet", 40)].reason == "not covered"
    # the grown crack is the same defect as in the first inspection
    assert by[("crack", 10)].defect_id == ch1[0].defect_id
    assert by[("crack", 10)].previous["length_mm"] == 500.0
    with reg.engine.connect() as conn:
        assert conn.execute(sa.select(sa.func.count()).select_from(DEFECTS)).scalar() == 6
        assert conn.execute(sa.select(sa.func.count()).select_from(MEASUREMENTS)).scalar() == 5 + 6
    # another tunnel is independent
    _, ch3 = reg.record_inspection("T2", "c.mcap", [Observed("crack", 10.0, 3.0, length_mm=500.0)])
    assert [c.status for c in ch3] == ["new"]
    assert len(reg.inspections("T1")) == 2
    reg.close()


def test_kinds_do_not_match_each_other_and_matching_is_one_to_one(tmp_path):
    reg = Register(f"sqlite:///{tmp_path / 'r.sqlite'}")
    reg.record_inspection("T", "a", [Observed("crack", 1.0, 1.0, length_mm=100.0)])
    _, ch = reg.record_inspection("T", "b", [Observed("water_inlet", 1.0, 1.0, area_m2=0.1),
                                             Observed("crack", 1.05, 1.0, length_mm=100.0),
                                             Observed("crack", 1.1, 1.0, length_mm=100.0)])
    st = sorted((c.kind, c.status) for c in ch)
    assert st == [("crack", "new"), ("crack", "unchanged"), ("water_inlet", "new")]
    reg.close()


def test_coverage_lookup_and_urls():
    cov = coverage_lookup([1.0, 1.1, 5.0], [2.0, 2.0, 2.0], [True, True, False])
    assert cov(1.05, 2.0) and not cov(5.0, 2.0) and not cov(3.0, 2.0)
    assert db_url("x/register.sqlite") == "sqlite:///x/register.sqlite"
    assert db_url("postgresql://u@h/db") == "postgresql://u@h/db"
