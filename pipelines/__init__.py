"""Staged file-to-file jobs run by ``make`` and by the ``chladni`` command line (:mod:`pipelines.cli`).

Each stage module implements one sub-command listed in :data:`pipelines.cli.COMMANDS`:

- its docstring is the command's description (``chladni COMMAND --help``);
- ``add_arguments(parser)`` declares the options, with defaults read from the library (the dataclass or the
  signature they configure), never written twice;
- ``run(args) -> int`` parses, calls the library, prints; it imports no other stage module (shared argument
  types and output helpers are in :mod:`pipelines._common`).

Keep heavy imports (torch, OpenCV, trackpy) inside ``run`` so that ``chladni --help`` stays fast. A stage
reads documented files, writes its outputs atomically and raises :class:`chladni_models.InputError` for bad
input (the CLI turns it into a one-line message and exit code 2). The library (:mod:`chladni_models`) never
imports this package.
"""
