"""Command line of gtrefine: parses arguments and hands over to the modules that do the work."""

from __future__ import annotations

from pathlib import Path

import click

from gtrefine import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gtrefine")
def main() -> None:
    """Drift-reduced ground truth for SemanticKITTI scene completion."""


@main.command()
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--seq", default="00", show_default=True, help="Sequence number to write (its image size picks the calibration).")
@click.option("--frames", type=click.IntRange(min=1), default=60, show_default=True, help="Number of scans.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of the scene, drive, noise and drift.")
@click.option("--drift", type=click.FloatRange(min=0), default=None, help="Scale of the drift in poses.txt (0: exact poses; default 1).")
@click.option("--speed", type=click.FloatRange(min=0, min_open=True), default=None, help="Metres driven a frame (default 1.0).")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="TOML file of generator settings (see synth.toml in any generated sequence).")
@click.option("--overwrite", is_flag=True, help="Replace an existing sequence folder.")
@click.option("--threads", type=click.IntRange(min=0), default=0, show_default=True, help="Ray-casting threads (0: all cores); output does not depend on it.")
def synth(out: Path, seq: str, frames: int, seed: int, drift: float | None, speed: float | None,
          config_file: Path | None, overwrite: bool, threads: int) -> None:
    """Synthesize a SemanticKITTI-style sequence with known truth into OUT/sequences/SEQ."""
    from gtrefine.config import ConfigError
    from gtrefine.kitti import DatasetError
    from gtrefine.synth import format_summary, load_synth_config, sequence_drift, synthesize

    try:
        config = load_synth_config(config_file, drift=drift, speed=speed)
        folder = synthesize(out, seq, frames, seed, config, overwrite=overwrite, progress=True, threads=threads)
    except (ConfigError, DatasetError, FileExistsError, ValueError) as error:
        raise click.ClickException(str(error)) from None
    click.echo(f"wrote {folder}")
    click.echo(format_summary(sequence_drift(folder)))


if __name__ == "__main__":
    main()
