"""The ``lego`` commands' glue, one module per command.

Each module has a ``run_*`` function (plain arguments in, a report dict out: what a
script or a test calls) and ``main(args)``, which the parser in :mod:`lego.cli`
dispatches to and which prints the report. Library modules below take objects and
configs; only these modules turn file names and flags into them.
"""
