"""firmware_sim.records: a field's view reads and writes the board's record itself."""

import numpy as np
import pytest

from firmware_sim.board import Board
from firmware_sim.params import ParameterTable
from firmware_sim.records import field_view
from firmware_sim.state import BOARD_STATE


def _paths(dtype: np.dtype, prefix: str = ""):
    for name in dtype.names:
        sub = dtype.fields[name][0]
        if sub.names:
            yield from _paths(sub, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", sub


def _get(record, path):
    for name in path.split("."):
        record = record[name]
    return record


def test_every_field_of_the_state_reads_and_writes_through_its_view():
    board = Board(ParameterTable())
    record = board.state[0]
    for path, dtype in _paths(BOARD_STATE):
        view = field_view(record, path)
        assert view.shape == (dtype.shape or (1,)), path
        if dtype.kind not in "fiub":
            continue
        view.flat[0] = 1
        assert np.asarray(_get(record, path)).flat[0] == 1, path
        view.flat[0] = 0
        assert np.asarray(_get(record, path)).flat[0] == 0, path


def test_a_read_only_record_gives_read_only_views():
    board = Board(ParameterTable())
    view = board.state.view()
    view.flags.writeable = False
    with pytest.raises(ValueError):
        field_view(view[0], "time_us")[0] = 5


def test_a_record_of_a_larger_array_is_refused():
    with pytest.raises(ValueError, match="one-record"):
        field_view(np.zeros(2, BOARD_STATE)[0], "time_us")
