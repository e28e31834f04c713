"""Python's fast way into a board's record: a field as an array view that the tick writes through.

A record's scalar field (state["fd"]["peak_specific_force_mps2"]) costs some 0.5 us to read from
Python, a nested one twice that: a few dozen such reads make up most of the commander's step. A
view's .item() costs a tenth. The commander, its monitors and the battery take their views once and
read them at their rates; the record's own dtype (firmware_sim.state) stays the one description.
"""

from __future__ import annotations

import numpy as np


def field_view(record: np.void, path: str) -> np.ndarray:
    """The field at `path` (dotted, "fd.peak_specific_force_mps2") of `record`, a record of a
    one-record array (a board's state or configuration), as a view into it: shape (1,) for a scalar
    field (read it with .item(), write it with [0] = ...), the field's own shape for an array field.
    Read-only if the record is."""
    records = record.base
    if not (isinstance(records, np.ndarray) and records.shape == (1,)):
        raise ValueError("field_view needs a record of a one-record array")
    view = records
    for name in path.split("."):
        view = view[name]
    return view if view.ndim == 1 else view[0]
