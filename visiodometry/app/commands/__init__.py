"""The verbs of the ``visiodometry`` command line, one module each (see
:mod:`visiodometry.app.cli`)."""
