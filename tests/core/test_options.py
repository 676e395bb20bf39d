"""The closed sets of option values (visiodometry.core.options): one definition each, the
same values as the layers that act on them, one message for a value outside the set."""

from __future__ import annotations

import pytest

from visiodometry.core.errors import InputError, naming_options
from visiodometry.core.options import (
    Alignment,
    DeltaUnit,
    ImageFormat,
    ShiftWindows,
    SmootherMode,
    StorageFormat,
    check_choice,
    choices,
)
from visiodometry.datasets.writers import FORMATS, IMAGE_FORMATS
from visiodometry.fusion.metrics import ALIGNMENTS
from visiodometry.fusion.smoother import MODES
from visiodometry.vision.shifts import WINDOWS


def test_each_closed_set_has_the_values_its_layer_acts_on() -> None:
    assert choices(SmootherMode) == MODES
    assert choices(ShiftWindows) == WINDOWS
    assert choices(StorageFormat) == FORMATS
    assert choices(ImageFormat) == IMAGE_FORMATS
    assert choices(Alignment) == ALIGNMENTS
    assert choices(DeltaUnit) == ("m",)


def test_a_value_outside_the_set_names_the_option_and_the_values() -> None:
    check_choice("windows", "fixed", ShiftWindows)
    with pytest.raises(InputError, match=r"^windows: expected 'aligned' or 'fixed', got 'x'$"):
        check_choice("windows", "x", ShiftWindows)
    with pytest.raises(
        InputError, match=r"^format: expected 'mcap', 'sqlite3', 'bag1' or 'folder', got 1$"
    ):
        check_choice("format", 1, StorageFormat)


def test_on_the_command_line_the_message_names_the_flag() -> None:
    with naming_options({"windows": "--windows"}), pytest.raises(InputError) as err:
        check_choice("windows", "sliding", ShiftWindows)
    assert str(err.value) == "--windows: expected 'aligned' or 'fixed', got 'sliding'"
