"""A run's tables as downloads: CSV for spreadsheets, JSON for scripts (the page's buttons, `evohil export`).

One definition of each table's columns, so the page and the CLI give the same
file.  A CSV cell holds one value: nested data (a genome, parent ids, who
measured an individual, an event's detail) goes in as compact JSON text.
"""

from __future__ import annotations

import csv
import io
import json
from typing import Any

from pydantic import BaseModel

# Left out of the CSV: derived views that the JSON carries whole (the decoded table, the named FSM) or bulky raw data.
CSV_OMITTED = {"decoded", "fsm", "raw"}


# Text a robot or an operator wrote (a firmware string, a host name, a failure's reason) could start with what a
# spreadsheet reads as a formula; such a cell gets a leading apostrophe (OWASP's advice for CSV injection).
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def _cell(value: Any) -> Any:
    if isinstance(value, (dict, list)):
        value = json.dumps(value, separators=(",", ":"), sort_keys=True)
    if isinstance(value, str) and value.startswith(FORMULA_STARTS):
        return "'" + value
    return value


def rows_of(records: list[BaseModel]) -> list[dict[str, Any]]:
    return [record.model_dump(mode="json") for record in records]


def as_csv(records: list[BaseModel], model: type[BaseModel]) -> str:
    """The records as CSV, columns in the model's field order (a header even with no rows)."""
    columns = [name for name in model.model_fields if name not in CSV_OMITTED]
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows_of(records):
        writer.writerow({name: _cell(row.get(name)) for name in columns})
    return out.getvalue()


def as_json(records: list[BaseModel]) -> str:
    return json.dumps(rows_of(records), indent=2) + "\n"
