"""Shared rendering helpers for the CLI (rich tables, compact matrices, JSON)."""

from __future__ import annotations

import errno
import math
import re
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from rich.cells import cell_len
from rich.console import Console
from rich.markup import RE_TAGS
from rich.text import Text

if TYPE_CHECKING:
    from rich.table import Table


class _Console(Console):
    """rich's Console, except that a closed stdout (``| head -1``) raises BrokenPipeError.

    rich's default puts /dev/null on stdout and exits 1, which reads as "a condition fails"; ``cli.main``
    turns the error into the quiet exit of a Unix tool whose reader went away (141).
    """

    def on_broken_pipe(self) -> None:
        self.quiet = True  # drop what rich still holds; nothing more is printed
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")


def stdout_console() -> Console:
    """A console bound to the current stdout (created per command: no global state); no ``:emoji:`` codes."""
    return _Console(file=sys.stdout, soft_wrap=True, highlight=False, emoji=False)


def fmt_num(x: float | None, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return f"{x:.{digits}g}"


def fmt_matrix(a: np.ndarray, max_entries: int = 9, digits: int = 4) -> str:
    """``0.8997`` for 1x1, ``[[..],[..]]`` for small matrices, ``<n x m>`` for big ones."""
    a = np.asarray(a)
    if a.size == 0:
        return "-"
    if a.size == 1:
        return fmt_num(float(a.ravel()[0]), digits)
    if a.size > max_entries:
        return f"<{a.shape[0]}x{a.shape[1]}>"
    return "[" + "; ".join(" ".join(fmt_num(float(x), digits) for x in row) for row in np.atleast_2d(a)) + "]"


def fmt_box(box: np.ndarray, digits: int = 6) -> str:
    return " x ".join(f"[{fmt_num(float(lo), digits)}, {fmt_num(float(hi), digits)}]" for lo, hi in np.atleast_2d(box))


def fmt_count(x: float) -> str:
    return f"{x:,.0f}" if x < 1e12 else f"{x:.3e}"


#: characters rich transforms when it prints (tabs expanded, some control codes removed): left to rich
_RICH_ONLY = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def markup_plain(markup: str) -> str:
    """The text rich prints for console markup, styles removed.

    Text without a tag (rich's RE_TAGS), an escaped ``\\[`` or a control character rich strips is
    returned as it is, without rich's parser (a matrix cell such as ``[-0.05, 0]``: start-up time).
    """
    if "[" not in markup or not (RE_TAGS.search(markup) or "\\[" in markup or _RICH_ONLY.search(markup)):
        return markup
    return Text.from_markup(markup, emoji=False).plain


def column_widths(headers: list[str], rows: list[list[str]]) -> list[int]:
    """The widest cell (in terminal cells, markup removed) of each column, its header included."""
    return [max(cell_len(markup_plain(c)) for c in (h, *(r[i] for r in rows))) for i, h in enumerate(headers)]


def table_width(widths: list[int]) -> int:
    """Width of a rich ``Table`` (default box, padding 1) of no-wrap columns this wide: what rich measures."""
    return sum(w + 2 for w in widths) + len(widths) + 1


def plain_output(console: Console) -> bool:
    """True when rich would print no style at all: no terminal, no forced colour, a Unicode encoding."""
    return (not console.is_terminal and console.color_system is None and not console.legacy_windows
            and console.encoding.startswith("utf"))  # = not console.options.ascii_only, without measuring the size


def emit(console: Console, markup: str) -> None:
    """``console.print(markup)``; on plain, soft-wrapped output the same text written directly (rich adds nothing)."""
    if plain_output(console) and console.soft_wrap and not _RICH_ONLY.search(markup):
        console.file.write(markup_plain(markup) + "\n")
    else:
        console.print(markup)


def plain_table(title: str, columns: list[tuple[str, str]], widths: list[int], rows: list[list[str]]) -> str | None:
    """The text rich prints for a table (default box, no styles) of ``columns`` (header, justify) this wide.

    ``None`` where rich's layout would do more than lay cells out: a title wider than the table, no rows,
    control characters (tabs, line breaks) or edge spaces in a cell, a justification other than left or right.
    """
    table_w = table_width(widths)
    cells = [[markup_plain(c) for c in r] for r in [[h for h, _ in columns], *rows]]
    head = markup_plain(title) if title else ""
    if (not rows or cell_len(head) > table_w or _RICH_ONLY.search(head) or any(j not in ("left", "right") for _, j in columns)
            or any(_RICH_ONLY.search(c) or c != c.strip() for r in cells for c in r)):
        return None

    def line(left: str, mid: str, right: str, fill: str) -> str:
        return left + mid.join(fill * (w + 2) for w in widths) + right

    def row(r: list[str], edge: str) -> str:
        padded = (c + " " * (w - cell_len(c)) if j == "left" else " " * (w - cell_len(c)) + c
                  for c, w, (_, j) in zip(r, widths, columns))
        return edge + edge.join(f" {c} " for c in padded) + edge

    out = [head] if title else []
    out += [line("┏", "┳", "┓", "━"), row(cells[0], "┃"), line("┡", "╇", "┩", "━"),
            *(row(r, "│") for r in cells[1:]), line("└", "┴", "┘", "─")]
    return "\n".join(out) + "\n"


def fit_table(console: Console, title: str, columns: list[tuple[str, str, int]], rows: list[list[str]],
              legend: dict[str, str] | None = None, narrow_hint: str = "") -> None:
    """Print a table that fits ``console.width`` without cutting a cell.

    ``columns`` are (header, justify, drop) with drop = 0 for columns always shown
    and 1, 2, ... for the order in which optional columns are dropped on narrow
    terminals. Headers in ``legend`` (short → long) are explained below the table.
    When even the essential columns do not fit, every row is printed as a block of
    ``header: value`` lines (a vertical layout), so no number is ever cut.
    """
    legend = legend or {}
    shown = list(range(len(columns)))
    droppable = sorted((c[2], i) for i, c in enumerate(columns) if c[2] > 0)
    widest = column_widths([c[0] for c in columns], rows)

    def build(idx: list[int]) -> Table:
        from rich.table import Table  # a terminal's table (plain output needs no rich layout)

        t = Table(title=title or None, title_justify="left")
        for i in idx:
            name, justify, _ = columns[i]
            t.add_column(name, justify=justify, no_wrap=True, width=widest[i])  # type: ignore[arg-type]  # not re-measured
        for r in rows:
            t.add_row(*(r[i] for i in idx))
        return t

    def width(idx: list[int]) -> int:
        return table_width([widest[i] for i in idx])

    while width(shown) > console.width and droppable:
        shown.remove(droppable.pop(0)[1])
    dropped = [columns[i][0] for i in range(len(columns)) if i not in shown]
    if width(shown) > console.width:
        if title:
            console.print(title)
        for r in rows:
            console.print(f"  {r[0]}")
            for i in range(1, len(columns)):
                console.print(f"    {columns[i][0]}: {r[i]}")
        dropped = []
        shown = list(range(len(columns)))
    else:
        text = plain_table(title, [columns[i][:2] for i in shown], [widest[i] for i in shown],
                           [[r[i] for i in shown] for r in rows]) if plain_output(console) else None
        if text is not None:
            console.file.write(text)
        else:
            console.print(build(shown))
    used = [columns[i][0] for i in shown]
    notes = [f"{k} = {v}" for k, v in legend.items() if set(k.split(", ")) <= set(used)]
    if notes:
        emit(console, "  " + "; ".join(notes))
    if dropped:
        emit(console, f"  not shown at {console.width} columns: {', '.join(dropped)}"
             + (f" ({narrow_hint})" if narrow_hint else " (a wider terminal or --json shows them)"))


class StderrProgress:
    """Progress of work that may take long, on stderr (stdout stays clean for pipes and --json).

    On a terminal: a rich bar (transient) with DONE/TOTAL, the time left and the time spent. Otherwise a
    heartbeat thread prints a plain line ``LABEL: MESSAGE: DONE/TOTAL, ETA N s, N s`` once the work has run
    ``delay`` seconds and then every ``every`` seconds, and a last line when it ends: a piped run is never
    silent for long. A new total, or fewer steps done than before, starts a new stage: its time left is
    estimated from its own steps.
    """

    def __init__(self, label: str, *, delay: float = 1.0, every: float = 3.0, tty: bool | None = None) -> None:
        self.label, self.delay, self.every = label, delay, every
        self.tty = sys.stderr.isatty() if tty is None else tty
        self.t0 = time.perf_counter()
        self.printed = False
        self.state = ""
        self._stage: tuple[float, int, int | None] = (self.t0, 0, None)  # (start, done at start, total)
        self._done = 0
        self._bar: Any = None
        self._task: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> StderrProgress:
        self.t0 = time.perf_counter()
        self._stage = (self.t0, 0, None)
        if self.tty:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.table import Column

            def fixed(width: int) -> Column:  # what is never squeezed on a narrow terminal (the counts, the times)
                return Column(no_wrap=True, min_width=width, justify="right")

            # 80 columns: the description (cut with "…") 32, bar 12, DONE/TOTAL 9, "ETA" 3, left 7, elapsed 7
            self._bar = Progress(TextColumn("[bold]{task.description}",
                                            table_column=Column(no_wrap=True, overflow="ellipsis", max_width=32)),
                                 BarColumn(bar_width=12, table_column=Column(min_width=12)),
                                 MofNCompleteColumn(table_column=fixed(9)), TextColumn("ETA", table_column=fixed(3)),
                                 TimeRemainingColumn(table_column=fixed(7)), TimeElapsedColumn(table_column=fixed(7)),
                                 console=Console(stderr=True), transient=True)
            self._bar.start()
            self._task = self._bar.add_task(self.label, total=None)
        else:
            self._thread = threading.Thread(target=self._beat, daemon=True)
            self._thread.start()
        return self

    def _beat(self) -> None:
        wait = self.delay
        while not self._stop.wait(wait):
            self._line()
            wait = self.every

    def eta(self, now: float | None = None) -> float | None:
        """Seconds left in the current stage at its rate so far (None before its first step or without a total)."""
        start, done0, total = self._stage
        now = time.perf_counter() if now is None else now
        if not total or self._done <= done0 or now <= start:
            return None
        return (total - self._done) * (now - start) / (self._done - done0)

    def update(self, done: int | None = None, total: int | None = None, message: str | None = None) -> None:
        """Report ``done`` of ``total`` steps and/or a ``message`` (what is being done now)."""
        new_stage = done is not None and (total != self._stage[2] or done < self._done)
        if new_stage:
            self._stage = (time.perf_counter(), done or 0, total)
        if done is not None:
            self._done = done
        parts = [p for p in (message, f"{done}/{total}" if done is not None and total else None) if p]
        self.state = ": ".join(parts)
        if self._bar is not None:
            description = f"{self.label}: {message}" if message else self.label
            if new_stage:  # a new task: rich's time left from this stage's steps only (and total None: no count)
                self._bar.remove_task(self._task)
                self._task = self._bar.add_task(description, total=total or None, completed=done or 0)
            else:
                self._bar.update(self._task, completed=done or 0, total=total or None, description=description)

    def _line(self) -> None:
        self.printed = True
        now = time.perf_counter()
        eta = self.eta(now)
        left = "" if eta is None or self.state in ("done", "stopped") else f", ETA {eta:.0f} s"
        print(f"{self.label}: {self.state + left + ', ' if self.state else ''}{now - self.t0:.0f} s",
              file=sys.stderr, flush=True)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self.printed:
            self.state = "done" if exc[0] is None else "stopped"
            self._line()


def json_ready(obj: Any) -> Any:
    """Plain JSON values: arrays to lists, non-finite floats to strings ("inf", "-inf", "nan")."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj


def print_json(obj: Any) -> None:
    """Write ``obj`` as strict JSON (no NaN/Infinity literals) to stdout."""
    import json  # only --json output needs it

    json.dump(json_ready(obj), sys.stdout, indent=2, allow_nan=False, default=_default)
    sys.stdout.write("\n")


def _default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


STATUS_STYLE = {"holds": "green", "fails": "red", "inconclusive": "yellow", "missing": "red",
                "not needed": "dim", "pass": "bold green", "fail": "bold red", "invalid": "bold red"}


def styled(status: str) -> str:
    style = STATUS_STYLE.get(status, "")
    return f"[{style}]{status}[/{style}]" if style else status
