"""mkdocs hook: the command-line page shows ``ibvs-jax ... --help`` as the code prints it.

A marker line ``<!-- ibvs-jax-help: tune -->`` in a page becomes a code block with
the help of that subcommand (``<!-- ibvs-jax-help: -->`` for the top level), taken
from ``ibvs_jax.cli.build_parser()`` at build time, so the page cannot drift from
the options the command line really has.
"""

from __future__ import annotations

import contextlib
import io
import os
import re

MARKER = re.compile(r"^<!-- ibvs-jax-help: *([a-z]*) *-->$", re.M)


def _help(sub: str) -> str:
    os.environ["COLUMNS"] = "100"  # argparse wraps at the terminal width: make it fixed
    from ibvs_jax.cli import build_parser  # late: only pages with a marker pay for the import

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        build_parser().parse_args([sub, "--help"] if sub else ["--help"])
    return out.getvalue().rstrip()


def on_page_markdown(markdown: str, **kwargs) -> str:  # noqa: ARG001
    return MARKER.sub(lambda m: f"```text\n$ ibvs-jax {m.group(1)} --help\n{_help(m.group(1))}\n```", markdown)
