"""The command line (``stackopt appendix | reproduce | search``): the top layer.

:mod:`.commands` parses and dispatches, :mod:`.reproduce` runs the study,
:mod:`.search` the belief search; only this package imports the example
problems (``stackopt.problems``).
"""

from .commands import appendix_table, build_parser, main

__all__ = ["appendix_table", "build_parser", "main"]
