"""Bench reports: a marked section of a markdown file with one table, and a JSON file of runs.

Every bench (``recede bench tasks``, ``planners``, ``live``) writes its results twice: a section
of ``BENCHMARKS.md`` between two marker lines (so the rest of the file stays) and a JSON file
with every field. A run of part of a bench's rows (some tasks, one transport, some planners)
keeps the other rows of the previous report, each with the date it ran on, and marks its own
``(new)``: a :class:`Report` says how a bench's rows are keyed and drawn, and does the merge.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

#: The mark on a row of this run when rows of earlier runs are kept beside it.
NEW = " (new)"

#: The heading of the list of success reasons under a table.
REASONS_HEADING = "Success criteria as judged:"


@dataclass(frozen=True)
class Report:
    """How one bench's table is drawn and merged.

    Attributes:
        begin: the marker line that opens the section.
        end: the marker line that closes it.
        columns: the table's header cells; the last is ``"date"``.
        key_columns: the columns that name a row (``("task",)``, ``("task", "transport")``).
        runs_field: the JSON file's list of result rows (``"tasks"``, ``"runs"``).
        cells: a result row's cells, :attr:`columns` but the date.
        order: the sort key of a row's key (default: the key itself).
    """

    begin: str
    end: str
    columns: tuple[str, ...]
    key_columns: tuple[str, ...]
    runs_field: str
    cells: Callable[[dict], list[str]]
    order: Callable[[tuple[str, ...]], object] | None = None

    def key(self, row: dict) -> tuple[str, ...]:
        """A result row's key (its :attr:`key_columns`' values)."""
        return tuple(str(row[c]) for c in self.key_columns)

    def label(self, key: tuple[str, ...]) -> str:
        """How a row is named in the list of reasons: ``task`` or ``task (transport)``."""
        return key[0] + "".join(f" ({k})" for k in key[1:])

    def section_rows(self, path: Path) -> dict[tuple[str, ...], dict]:
        """The section's rows as written: key -> ``{"cells", "date", "reason"}``.

        ``cells`` are in :attr:`columns` order but the date (a column the file lacks reads
        "-"); ``date`` is the row's own, else the section's "run on" date; ``reason`` is its
        line under :data:`REASONS_HEADING` (or None).
        """
        table, body = section_table(path, self.begin, self.end)
        run_on = re.search(r"run on (\d{4}-\d{2}-\d{2})", body)
        rows = {}
        for row in table:
            if not all(c in row for c in self.key_columns):
                continue
            if "successes" not in row and "success" in row:
                row["successes"] = row["success"]  # a row of one seed, written before --seeds
            date = row.get("date", run_on.group(1) if run_on else "-").removesuffix(NEW)
            rows[tuple(row[c] for c in self.key_columns)] = {
                "cells": [row.get(c, "-") for c in self.columns[:-1]], "date": date,
                "reason": None}
        labels = {self.label(k): k for k in rows}
        for line in body.splitlines():
            if not line.startswith("- "):
                continue
            for label, key in labels.items():  # labels may hold spaces: match them whole
                if line.startswith(f"- {label}: "):
                    rows[key]["reason"] = line[len(label) + 4:]
        return rows

    def kept(self, rows: Sequence[dict], output: str, json_path: str,
             partial: bool) -> tuple[list[dict], list[dict]]:
        """What a run keeps of the previous report.

        Args:
            rows: this run's result rows.
            output: the markdown file ("" for none).
            json_path: the JSON file ("" for none).
            partial: whether the run covers only part of the bench's rows (a full run keeps
                nothing).

        Returns:
            The earlier result rows from the JSON file that this run did not redo (each with
            its date), and the rows to draw beside this run's: those result rows, and the
            markdown's rows for keys the JSON file lacks.
        """
        if not partial:
            return [], []
        fresh = {self.key(r) for r in rows}
        earlier = []
        if json_path and Path(json_path).is_file():
            last = json.loads(Path(json_path).read_text())
            earlier = [{**r, "date": r.get("date", last.get("date", "-"))}
                       for r in last.get(self.runs_field, []) if self.key(r) not in fresh]
        drawn = {self.key(r): r for r in earlier}  # the JSON has every field: it wins
        if output:
            for key, row in self.section_rows(Path(output)).items():
                if key not in fresh:
                    drawn.setdefault(key, row)
        return earlier, list(drawn.values())

    def table(self, rows: Sequence[dict], date: str, kept: Sequence[dict] = ()) -> list[str]:
        """The table's lines and the reasons under it, sorted by key.

        Args:
            rows: this run's result rows (each with ``reason``).
            date: this run's date (with :data:`NEW` where rows are kept beside it).
            kept: earlier rows (result rows with their ``date``, or :meth:`section_rows`').
        """
        mark = NEW if kept else ""
        drawn = [(self.cells(r), date + mark, r.get("reason")) for r in rows]
        drawn += [(r["cells"] if "cells" in r else self.cells(r), r.get("date") or "-",
                   r.get("reason")) for r in kept]
        drawn.sort(key=lambda d: (self.order or (lambda k: k))(self._cell_key(d[0])))
        lines = ["| " + " | ".join(self.columns) + " |", "|" + "---|" * len(self.columns)]
        lines += ["| " + " | ".join([*cells, when]) + " |" for cells, when, _ in drawn]
        lines += ["", REASONS_HEADING, ""]
        lines += [f"- {self.label(self._cell_key(cells))}: {reason}"
                  for cells, _, reason in drawn if reason]
        return lines

    def _cell_key(self, cells: Sequence[str]) -> tuple[str, ...]:
        return tuple(cells[self.columns.index(c)] for c in self.key_columns)


def kept_note(kept: Sequence[dict]) -> str:
    """The sentence a section's introduction adds when it keeps rows of earlier runs."""
    if not kept:
        return ""
    return (f" Rows marked `{NEW.strip()}` ran on this date and machine; the others are kept "
            "from earlier runs, on the dates shown.")


def section_table(path: Path, begin: str, end: str) -> tuple[list[dict[str, str]], str]:
    """The table of a marked markdown section as written, and the section's text.

    Returns:
        One dict per table row (header cell -> cell; a short row lacks the missing columns), and
        the text between the markers ("" when the file or the section is missing).
    """
    text = path.read_text() if path.exists() else ""
    if begin not in text or end not in text:
        return [], ""
    body = text.split(begin, 1)[1].split(end, 1)[0]
    header, rows = None, []
    for line in body.splitlines():
        if not line.startswith("|") or set(line) <= set("|-: "):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            header = cells
        else:
            rows.append(dict(zip(header, cells, strict=False)))
    return rows, body


def write_section(path: Path, lines: Sequence[str], begin: str, end: str) -> None:
    """Replaces (or appends) a marked section of a markdown file.

    Args:
        path: the markdown file (created if missing).
        lines: the section, its ``begin`` and ``end`` marker lines included.
        begin: the marker line that opens the section in the file.
        end: the marker line that closes it.
    """
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    section = "\n".join(lines)
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + section + rest.split(end, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    path.write_text(text)


def publish(section: Sequence[str], kept: int, output: str, json_path: str, payload: dict,
            begin: str, end: str) -> None:
    """Prints a bench's new rows, then writes its section and its JSON file (where given).

    Args:
        section: the markdown section's lines.
        kept: how many rows of earlier runs are in it (then only the new rows are printed).
        output: the markdown file ("" to skip).
        json_path: the JSON file ("" to skip).
        payload: what the JSON file holds.
        begin: the marker line that opens the section.
        end: the marker line that closes it.
    """
    table = [line for line in section if line.startswith("|")]
    print("\n".join(table[:2] + [line for line in table[2:] if NEW in line or not kept]))
    if kept:
        print(f"(kept {kept} row(s) of earlier runs)")
    if output:
        write_section(Path(output), section, begin, end)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(payload, indent=2) + "\n")
    if output or json_path:
        print(f"wrote {' and '.join(x for x in (output, json_path) if x)}", file=sys.stderr)
