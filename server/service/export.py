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
# The columns that hold a fitness (or a fitness's error): their CSV header names the run's unit, "fitness (m)", "max (counts)",
# where the kind declares one (RunView.fitness_unit); a pure number keeps the plain name.  The JSON keeps the plain names
# (its scripts read the unit from the run).
FITNESS_COLUMNS = frozenset({"fitness", "predicted_fitness", "predicted_error", "max", "mean", "min", "best"})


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


def csv_header(name: str, fitness_unit: str = "") -> str:
    """A column's CSV header: a fitness column with the run's unit, "fitness (m)"; any other, and any of a unitless run, as named."""
    return f"{name} ({fitness_unit})" if fitness_unit and name in FITNESS_COLUMNS else name


def as_csv(records: list[BaseModel], model: type[BaseModel], fitness_unit: str = "") -> str:
    """The records as CSV, columns in the model's field order (a header even with no rows), fitness columns headed with their unit."""
    columns = [name for name in model.model_fields if name not in CSV_OMITTED]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([csv_header(name, fitness_unit) for name in columns])
    for row in rows_of(records):
        writer.writerow([_cell(row.get(name)) for name in columns])
    return out.getvalue()


def as_json(records: list[BaseModel]) -> str:
    return json.dumps(rows_of(records), indent=2) + "\n"
