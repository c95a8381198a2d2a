"""Command line of cdmodels: parses arguments and hands over to the modules that do the work."""

from __future__ import annotations

import click

from cdmodels import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cdmodels")
def main() -> None:
    """Point-cloud VAE and diffusion teacher for LiDAR scene completion."""


if __name__ == "__main__":
    main()
