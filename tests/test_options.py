from __future__ import annotations

import pytest

from gtrefine.errors import OptionError, UserError
from gtrefine.pipeline.options import RunOptions, frames_within, parse_frame_range


def test_a_frame_range_is_half_open_and_either_end_may_be_left_out():
    assert parse_frame_range(None) is None and parse_frame_range("  ") is None
    assert frames_within(parse_frame_range("2:5"), 10) == range(2, 5)
    assert frames_within(parse_frame_range(":3"), 10) == range(0, 3)
    assert frames_within(parse_frame_range("7:"), 10) == range(7, 10)
    assert frames_within(parse_frame_range("4"), 10) == range(4, 5)  # one frame
    assert frames_within(None, 10) == range(10)


@pytest.mark.parametrize("text", ["a:b", "5:3", "-1:4", "3:3", "1:2:3"])
def test_a_malformed_range_is_a_user_error_naming_the_option(text):
    with pytest.raises(OptionError, match=f"--frames {text!r}"):
        parse_frame_range(text)


def test_a_range_past_the_sequence_names_its_frames():
    with pytest.raises(OptionError, match="frames 0..9"):
        frames_within(parse_frame_range("5:20"), 10)
    with pytest.raises(OptionError, match="frames 0..9"):
        frames_within(parse_frame_range("12:"), 10)


def test_run_options_are_validated_once_and_frozen():
    options = RunOptions(frames="2:4", workers=3)
    assert options.frames == range(2, 4)
    with pytest.raises(Exception):
        options.workers = 1  # frozen
    assert options.replace(seq="08").seq == "08" and options.seq is None
    for bad in ({"workers": 0}, {"fmt": "csv"}, {"backend": "spark"}, {"scheduler": "tcp://h:1"}):
        with pytest.raises(UserError):
            RunOptions(**bad)
    assert (
        RunOptions(backend="dask", scheduler="tcp://h:1").backend_description()
        == "dask at tcp://h:1"
    )
