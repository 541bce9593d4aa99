"""The ``lever-flow`` command line from a checkout, without installing: ``python cli.py --help``. The
installed ``lever-flow`` script runs ``lever_flow.cli``, where the commands live."""

from lever_flow.cli import app, console_script  # noqa: F401  (app: for Typer's test runner)

if __name__ == "__main__":
    console_script()
