"""A pytest plugin (``-p nbval_history`` in pyproject.toml): nbval runs the course's notebooks as Jupyter does.

nbval sends every cell to the kernel with ``store_history=False``. IPython decides whether a
trailing ``;`` silences a cell's value from the history, so under nbval ``show(...);`` would print
``<Axes: ...>`` where Jupyter prints nothing, and every such cell would differ from its stored
output. Cells are run with ``store_history=True`` here, as Jupyter runs them.
"""

from __future__ import annotations

import nbval.kernel


def _execute_as_jupyter_does(self, cell_input, allow_stdin=None):
    return self.kc.execute(cell_input, store_history=True, allow_stdin=allow_stdin, stop_on_error=False)


nbval.kernel.RunningKernel.execute_cell_input = _execute_as_jupyter_does
