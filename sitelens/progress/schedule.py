"""The 4D part: a construction schedule (planned finish date per element) against the date the
photos were taken, and the D4AR progress states and colours.

Schedule CSV: a header with ``planned_finish`` (ISO date, YYYY-MM-DD) and ``guid`` (the IFC
GlobalId) or ``name`` (the element's IFC Name; every element of that name); a row may name an
aggregate (an IfcRoof, an IfcStair) either way, and its parts take the date. Elements not listed
have no date. States:

==============  ===================================  =========
state           meaning                              colour
==============  ===================================  =========
on_schedule     built, due by the photos' date       green
ahead           built, not due yet                   blue
behind          not built, due                       red
not_due         not built, not due yet               grey
not_built       not built (no schedule date)         orange
built           built (no schedule date)             green
not_observed    too little of it seen to tell        yellow
==============  ===================================  =========
"""
from __future__ import annotations

import csv
import io
import re
from datetime import date
from pathlib import Path

from sitelens.errors import FormatError
from sitelens.io.ifc import IfcPlan

COLOURS: dict[str, tuple[int, int, int]] = {
    "on_schedule": (46, 157, 79), "built": (46, 157, 79), "ahead": (49, 130, 189), "behind": (215, 48, 31),
    "not_due": (150, 150, 150), "not_built": (253, 141, 60), "not_observed": (255, 214, 64)}


#: the schedule's columns that sitelens reads (any others, "Notes" say, are passed over)
READ_COLUMNS = ("guid", "name", "planned_finish")

_ISO_DAY = re.compile(r"[0-9]{4}-[0-9]{2}-[0-9]{2}")


def parse_day(text: str) -> date:
    """A calendar date written YYYY-MM-DD, and only so: ValueError otherwise. (Python 3.11's
    ``date.fromisoformat`` also takes 20260504, 2026-W19-1 and 2026W191, which a schedule cell or
    --as-of that means something else would be read as without a word.)"""
    if not _ISO_DAY.fullmatch(text):
        raise ValueError(f"not YYYY-MM-DD: {text!r}")
    return date.fromisoformat(text)


def read_schedule(path: Path, plan: IfcPlan) -> dict[str, date]:
    """GlobalId → planned finish date. A row may name an aggregate (an IfcRoof): its parts get
    the date, unless a row of the part itself gives one. FormatError naming the file and line for
    a bad row (a planned_finish not written YYYY-MM-DD), an element the plan does not have or one
    listed twice with two dates, and naming the file for a header that names a column it reads
    (``READ_COLUMNS``) twice and for a schedule that lists nothing."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise FormatError(f"{path}: cannot read the schedule ({e})") from None
    rows = csv.DictReader(io.StringIO(text))
    names = [(c or "").strip() for c in rows.fieldnames or []]
    # only a column that is read: DictReader keeps the last one's cell, unsaid (two "Notes" are fine)
    twice = next((c for i, c in enumerate(names) if c in READ_COLUMNS and c in names[:i]), None)
    if twice is not None:
        raise FormatError(f"{path}:{rows.line_num}: the header names column {twice!r} twice")
    cols = set(rows.fieldnames or [])
    if "planned_finish" not in cols or not ({"guid", "name"} & cols):
        raise FormatError(f"{path}: the schedule needs a header with planned_finish and guid or name, "
                          f"got {', '.join(sorted(cols)) or 'none'}")
    guids = {e.guid for e in plan.elements}
    by_name: dict[str, list[str]] = {}
    for e in plan.elements:
        by_name.setdefault(e.name, []).append(e.guid)
    out: dict[str, date] = {}
    from_aggregate: dict[str, date] = {}     # a row of the element itself wins over its aggregate's
    seen: dict[str, tuple[int, date]] = {}   # guid → (line, date) of its own row
    seen_agg: dict[str, tuple[int, date, str]] = {}   # part guid → (line, date, aggregate) of an aggregate's row

    def own(g: str, d: date, line: int) -> None:
        if g in seen and seen[g][1] != d:
            raise FormatError(f"{path}:{line}: {g!r} is also on line {seen[g][0]} with another date "
                              f"({seen[g][1]} against {d})")
        seen[g] = (line, d)
        out[g] = d

    def aggregate(g: str, d: date, line: int) -> None:
        """The date of aggregate g's row (by GlobalId or by name) to each of its parts."""
        for p in plan.parts[g]:
            if p in seen_agg and seen_agg[p][1] != d:
                ln, d0, a = seen_agg[p]
                what = f"{g!r} is also on line {ln}" if a == g else f"its part {p!r} is also in {a!r} on line {ln}"
                raise FormatError(f"{path}:{line}: {what} with another date ({d0} against {d})")
            seen_agg[p] = (line, d, g)
            from_aggregate[p] = d

    for row in rows:
        line = rows.line_num
        try:
            d = parse_day((row.get("planned_finish") or "").strip())
        except ValueError:
            raise FormatError(f"{path}:{line}: planned_finish {row.get('planned_finish')!r} is not a date "
                              "(YYYY-MM-DD)") from None
        g, n = (row.get("guid") or "").strip(), (row.get("name") or "").strip()
        if g:
            if g in plan.parts:                 # an aggregate (a roof, a stair): its parts
                aggregate(g, d, line)
                continue
            if g not in guids:
                if g in plan.left_out:
                    raise FormatError(f"{path}:{line}: GlobalId {g!r} is an {plan.left_out[g]}, a class not "
                                      f"compared (spaces, openings, furnishings, or left out by --classes)")
                if g in plan.without_geometry:
                    raise FormatError(f"{path}:{line}: GlobalId {g!r} is an {plan.without_geometry[g]} with no body "
                                      f"geometry and no parts in {plan.path.name}: nothing to compare")
                raise FormatError(f"{path}:{line}: no element with GlobalId {g!r} in {plan.path.name}")
            own(g, d, line)
        elif n:                                 # every element and every aggregate of that name
            aggs = plan.aggregate_names.get(n, ())
            if n not in by_name and not aggs:
                raise FormatError(f"{path}:{line}: no element named {n!r} in {plan.path.name}")
            for g in by_name.get(n, ()):
                own(g, d, line)
            for g in aggs:
                aggregate(g, d, line)
        else:
            raise FormatError(f"{path}:{line}: the row names no guid and no name")
    out = from_aggregate | out
    if not out:
        raise FormatError(f"{path}: the schedule lists no element")
    return out


def progress_state(status: str, planned_finish: date | None, as_of: date | None) -> str:
    """The D4AR state of an element from its status and its schedule date (see the table)."""
    if status == "not_observed":
        return "not_observed"
    if planned_finish is None or as_of is None:
        return status
    due = planned_finish <= as_of
    if status == "built":
        return "on_schedule" if due else "ahead"
    return "behind" if due else "not_due"
