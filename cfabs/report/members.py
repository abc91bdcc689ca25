"""Names of the subsystems that share one printed row, written so that none is hidden.

``room1, room6`` for two, ``room2–room5`` for a consecutive run and ``room3, room6, …, room198 (every 3rd)``
for an arithmetic run of numbered names; past ``limit`` pieces the rest is counted, never dropped silently.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence

_NUMBERED = re.compile(r"^(.*?)(\d+)$")


def _ordinal(n: int) -> str:
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def _runs(names: Sequence[str]) -> list[tuple[str, int]]:
    """(text, names it stands for) in the given order: runs of numbered names with one prefix and one step are
    compressed (consecutive from three names, other steps from four)."""
    parsed = []
    for nm in names:
        m = _NUMBERED.match(nm)
        parsed.append((m.group(1), int(m.group(2)), len(m.group(2))) if m and not m.group(2).startswith("0") else None)
    pieces: list[tuple[str, int]] = []
    i = 0
    while i < len(names):
        p = parsed[i]
        j = i + 1
        if p is not None and i + 2 < len(names):
            q = parsed[i + 1]
            step = q[1] - p[1] if q is not None and q[0] == p[0] else 0
            if step > 0:
                while j < len(names):
                    r, last = parsed[j], parsed[j - 1]
                    if r is None or last is None or r[0] != p[0] or r[1] - last[1] != step:
                        break
                    j += 1
                if j - i >= (3 if step == 1 else 4):  # "a, b, …, z" is shorter than the list from four on
                    first, last_name = names[i], names[j - 1]
                    pieces.append((f"{first}–{last_name}" if step == 1 else
                                   f"{first}, {names[i + 1]}, …, {last_name} (every {_ordinal(step)})", j - i))
                    i = j
                    continue
                j = i + 1
        pieces.append((names[i], 1))
        i = j
    return pieces


def describe_members(names: Iterable[str], *, limit: int = 8) -> str:
    """Every name of ``names``, compressed where they form numbered runs, e.g. ``room1–room4, room6``.

    Parameters
    ----------
    names
        Subsystem names in network order.
    limit
        Pieces shown before the rest is summarised as ``… and k more`` (k counts names, not pieces).
    """
    names = list(names)
    pieces = _runs(names)
    if len(pieces) <= limit:
        return ", ".join(text for text, _ in pieces)
    shown = pieces[:limit]
    covered = sum(count for _, count in shown)
    return ", ".join(text for text, _ in shown) + f", … and {len(names) - covered} more"


def group_rows(names: Sequence[str], rows: Sequence[object]) -> list[tuple[list[str], int]]:
    """Group equal ``rows`` (any hashable key per name): (member names, index of the first) in first-seen order."""
    groups: dict[object, tuple[list[str], int]] = {}
    for k, (nm, key) in enumerate(zip(names, rows)):
        if key in groups:
            groups[key][0].append(nm)
        else:
            groups[key] = ([nm], k)
    return list(groups.values())
