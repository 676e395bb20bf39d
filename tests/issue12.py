"""The cases of issue 12 and the test that checks each (``tests/test_issue12_catalogue.py``).

Every case of the issue is named here once, with the test that runs its check. The checks
stay in the modules that hold their inputs (one short simulated run each); the catalogue
refers to them and does not copy them: ``tests/conftest.py`` marks each referenced test
``issue12``, so ``pytest -m issue12`` runs the whole catalogue, every case once, and the
catalogue test fails when a case names a test that does not exist.

Section 4 (one-line errors) has a catalogue of its own, ``tests/test_error_catalogue.py``:
each of its cases is a parameter of its ``test_catalogue``; section 6 is the fuzzing suite.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Case:
    """One case of the issue: its section, a short name, what went wrong before, and the
    test (pytest node id relative to ``tests/``) that checks it now."""

    section: int
    name: str
    was: str
    test: str


_COMMANDS = "app/test_commands.py"
_BAD = "app/test_bad_input.py"
_ATOMIC = "core/test_atomic.py"
_OUTPUT = f"{_COMMANDS}::test_output_never_replaces_what_is_not_its_own"
_KILLED = f"{_COMMANDS}::test_killed_runs_leave_no_process_and_lose_no_output"

CASES: tuple[Case, ...] = (
    # 1. data loss through -o
    Case(1, "output-at-the-rig", "-o RIG replaced the rig file with a folder", _OUTPUT),
    Case(1, "output-at-the-recording", "-o REC replaced the input recording", _OUTPUT),
    Case(1, "output-inside-an-input", "-o REC/out wrote into the recording", _OUTPUT),
    Case(1, "output-holding-an-input", "-o a folder holding the recording", _OUTPUT),
    Case(1, "output-at-the-working-directory", "-o . failed half-way, a temporary left", _OUTPUT),
    Case(1, "output-at-a-parent-or-root", "-o .., -o / or the home folder", _OUTPUT),
    Case(1, "output-at-an-unrelated-folder", "-o a folder of photos replaced it", _OUTPUT),
    Case(1, "output-file-for-folder", "a file replaced by an output folder", _OUTPUT),
    Case(1, "overwrite-from-a-configuration", "a saved configuration carried overwrite", _OUTPUT),
    Case(
        1,
        "only-an-earlier-output-of-its-kind",
        "any folder at the path was replaced",
        f"{_ATOMIC}::test_an_output_replaces_only_an_earlier_output_of_its_kind",
    ),
    Case(
        1,
        "never-inputs-roots-home",
        "inputs, roots and the home folder could be replaced",
        f"{_ATOMIC}::test_never_the_working_directory_home_roots_or_inputs",
    ),
    Case(
        1,
        "tape-output-at-a-folder",
        "calibrate tape -o DIR ended in IsADirectoryError after the calibration",
        f"{_ATOMIC}::test_plain_writers_refuse_the_other_type_of_entry",
    ),
    Case(
        1,
        "failed-write-keeps-the-earlier-output",
        "a run failing while writing left a partial output",
        f"{_ATOMIC}::test_atomic_dir_replaces_only_when_complete",
    ),
    # 2. silent wrong results
    Case(
        2,
        "frame-size",
        "128x128 frames with a rig for 256x256: 50 % heading error, exit 0",
        f"{_BAD}::test_frames_not_the_rigs_size_are_an_error",
    ),
    Case(
        2,
        "frozen-camera",
        "100 repeated frames: fused path 57 % off, both wheels 'spinning'",
        f"{_BAD}::test_both_cameras_frozen_the_wheels_carry_and_no_slip",
    ),
    Case(
        2,
        "one-camera-frozen",
        "one camera repeating its frames",
        f"{_BAD}::test_one_camera_frozen_the_other_and_the_wheels_carry",
    ),
    Case(
        2,
        "still-robot-not-frozen",
        "(the frozen check must not flag a robot standing still)",
        f"{_BAD}::test_a_still_robot_with_live_cameras_is_not_frozen",
    ),
    Case(
        2,
        "wheels-stopping-early",
        "wheels.csv cut at a line end: 'problems: none', exit 0",
        f"{_BAD}::test_wheels_that_stop_early_are_reported_and_fail_under_strict",
    ),
    Case(
        2,
        "black-first-frame",
        "one black first frame refused the whole run",
        f"{_BAD}::test_a_black_first_frame_starts_the_run_at_the_next",
    ),
    Case(
        2,
        "camera-drop-out",
        "a 5 s drop-out integrated the wheels as one arc (0.4 mm became 8.9 mm)",
        f"{_BAD}::test_a_camera_drop_out_keeps_the_wheels_at_their_own_rate",
    ),
    # 3. processes
    Case(3, "sigterm", "SIGTERM left the trackers running", f"{_KILLED}[SIGTERM]"),
    Case(3, "sigkill", "SIGKILL left its temporary folder forever", f"{_KILLED}[SIGKILL]"),
    Case(
        3,
        "killed-tracker",
        "a killed tracker was a RuntimeError with a traceback",
        f"{_KILLED}[SIGKILL to a tracker]",
    ),
    Case(
        3,
        "killed-tracker-in-the-library",
        "the pipeline's error named neither camera nor signal",
        "app/test_pipeline.py::test_a_killed_tracker_is_an_error_naming_its_camera",
    ),
    Case(
        3,
        "signals-end-the-run",
        "SIGTERM was a traceback; a swallowed signal still wrote outputs",
        "app/test_cli.py::test_sigterm_and_ctrl_c_end_the_run_and_write_nothing",
    ),
    Case(
        3,
        "signal-during-replacement",
        "a signal between the two renames left no result at the path",
        f"{_ATOMIC}::test_signals_wait_until_the_output_is_in_place",
    ),
    Case(
        3,
        "stale-temporaries",
        "temporaries of killed runs stayed forever",
        f"{_ATOMIC}::test_stale_temporaries_go_and_those_in_use_stay",
    ),
    Case(
        3,
        "killed-half-way-through-a-replacement",
        "the old result lost when killed between the renames",
        f"{_ATOMIC}::test_a_replacement_killed_half_way_is_undone_by_the_next_run",
    ),
    Case(
        3,
        "concurrent-runs",
        "two runs into one folder both exited 0, the later silently won",
        f"{_COMMANDS}::test_a_second_run_into_the_same_output_refuses",
    ),
    Case(
        3,
        "concurrent-claims",
        "(the lock itself, and its release when a run dies)",
        f"{_ATOMIC}::test_a_second_run_refuses_while_the_first_holds_the_output",
    ),
    # 4. tracebacks and unclear errors: one parameter of the section's own catalogue each
    Case(4, "one-line-errors", "see tests/test_error_catalogue.py", "test_error_catalogue.py"),
    # 5. memory
    Case(
        5,
        "frames-stream",
        "frames read in constant memory",
        "datasets/test_recording.py::test_frames_stream_in_constant_memory",
    ),
    # 6. the fuzzing suite
    Case(6, "fuzzing", "every format and text input, mutated", "fuzz/test_fuzz.py"),
)
