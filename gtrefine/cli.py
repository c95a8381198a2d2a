"""Command line of gtrefine: parses arguments and hands over to the modules that do the work."""

from __future__ import annotations

import click

from gtrefine import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gtrefine")
def main() -> None:
    """Drift-reduced ground truth for SemanticKITTI scene completion."""


if __name__ == "__main__":
    main()
