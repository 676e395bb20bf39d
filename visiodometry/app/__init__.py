"""The application (layer 5, the top): what wires the layers together for users.

:mod:`~visiodometry.app.pipeline` (a recording end to end: tracking, motion, fusion),
:mod:`~visiodometry.app.outputs` (the run folders), :mod:`~visiodometry.app.config`,
:mod:`~visiodometry.app.calibrate` (the calibration commands' work),
:mod:`~visiodometry.app.slip_report` (slip reports and their plots), the demo
(:mod:`~visiodometry.app.demo`, :mod:`~visiodometry.app.demo_report`), the shift benchmark
(:mod:`~visiodometry.app.shift_bench`) and the command line (:mod:`~visiodometry.app.cli`,
one module per verb in :mod:`visiodometry.app.commands`).
"""
