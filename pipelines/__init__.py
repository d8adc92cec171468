"""Staged file-to-file jobs run by ``make`` and by the ``chladni`` CLI.

Each module here that defines ``COMMAND`` is a sub-command of ``chladni`` (found automatically):

- ``COMMAND``: the sub-command name; ``ORDER``: its place in ``chladni --help``;
- the module docstring: first line is the one-line help, the rest the description;
- ``add_arguments(parser)`` and ``run(args) -> int``.

Keep heavy imports (torch, OpenCV, trackpy) inside ``run`` so that ``chladni --help`` stays fast. A stage
reads documented files, writes its outputs atomically and raises :class:`chladni_models.InputError` for bad
input (the CLI turns it into a one-line message and exit code 2).
"""
