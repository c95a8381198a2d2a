"""A corpus of synthetic streets: training streets and held-out validation streets.

``synthesize_corpus(root, (train, val), frames, seed, config)`` writes ``train + val`` sequences
``00, 01, ...`` into ``root/sequences/``: the first ``train`` are the training streets, the rest the
validation streets. Each street has its own seed (``seed + i``: its own buildings, furniture, drive,
noise and drift); street 00 takes ``config`` as it is, every other street its own layout and drift,
drawn from the street's seed within the ranges of ``STREET_RANGES`` on top of ``config``.
``root/corpus.json`` says which sequence is which, with
each street's seed and settings, so a model config can name its splits and a table its streets.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from gtrefine.errors import SynthError
from gtrefine.io.atomic import atomic_write_json
from gtrefine.synth.config import SynthConfig
from gtrefine.synth.sequence import synthesize

CORPUS_FILE = "corpus.json"
CORPUS_STREAM = 1_000_003  # the random stream of the layout draws, apart from the generator's own
# Per street, uniform in [low, high] (integers for int fields): layout and drift vary by street.
STREET_RANGES: dict[str, tuple[float, float]] = {
    "drift": (0.5, 2.0),
    "heading_amplitude_deg": (5.0, 25.0),
    "lanes_per_direction": (1, 2),
    "setback_max": (1.0, 5.0),
    "building_height_min": (5.0, 9.0),
    "gap_probability": (0.15, 0.45),
    "parked_car_probability": (0.3, 0.8),
    "tree_spacing": (9.0, 25.0),
    "pole_spacing": (15.0, 30.0),
}


def street_config(base: SynthConfig, street_seed: int) -> SynthConfig:
    """``base`` with the layout and drift of the street of ``street_seed``."""
    rng = np.random.default_rng([street_seed, CORPUS_STREAM])
    values: dict[str, Any] = {}
    for name, (low, high) in STREET_RANGES.items():
        if isinstance(getattr(base, name), int):
            values[name] = int(rng.integers(int(low), int(high) + 1))
        else:
            values[name] = round(float(rng.uniform(low, high)), 3)
    values["building_height_max"] = max(base.building_height_max, values["building_height_min"])
    return dataclasses.replace(base, **values)


def corpus_sequences(train: int, val: int) -> tuple[list[str], list[str]]:
    """The sequence names of the training and the validation streets."""
    names = [f"{i:02d}" for i in range(train + val)]
    return names[:train], names[train:]


def synthesize_corpus(
    root: str | os.PathLike,
    streets: tuple[int, int],
    frames: int,
    seed: int = 0,
    config: SynthConfig = SynthConfig(),
    *,
    overwrite: bool = False,
    progress: bool = False,
    threads: int = 0,
) -> dict[str, Any]:
    """Writes the corpus (see the module docstring) of ``streets`` = (training, validation)
    streets and returns what ``corpus.json`` holds."""
    train, val = streets
    if train < 1 or val < 1:
        raise SynthError(f"--train {train} --val {val}: a corpus needs at least one street of each")
    if train + val > 100:
        raise SynthError(f"--train {train} --val {val}: at most 100 streets (sequences 00 .. 99)")
    train_names, val_names = corpus_sequences(train, val)
    streets = []
    for i, name in enumerate(train_names + val_names):
        street_seed = seed + i
        # Street 00 is the given config itself: with seed 0 it is `gtrefine synth --seed 0`'s
        # street.
        settings = config if i == 0 else street_config(config, street_seed)
        synthesize(
            root,
            name,
            frames,
            street_seed,
            settings,
            overwrite=overwrite,
            progress=progress,
            threads=threads,
        )
        streets.append(
            {
                "sequence": name,
                "split": "train" if name in train_names else "val",
                "seed": street_seed,
                **{key: getattr(settings, key) for key in STREET_RANGES},
            }
        )
    corpus = {
        "frames": frames,
        "seed": seed,
        "train_sequences": train_names,
        "val_sequences": val_names,
        "streets": streets,
    }
    # written last, whole and never through a link: a corpus.json names only finished streets
    atomic_write_json(Path(root) / CORPUS_FILE, corpus)
    return corpus


def format_corpus(corpus: dict[str, Any]) -> str:
    lines = [
        f"{len(corpus['streets'])} streets of {corpus['frames']} frames: train "
        f"{', '.join(corpus['train_sequences'])}; validation "
        f"{', '.join(corpus['val_sequences'])}"
    ]
    for street in corpus["streets"]:
        lines.append(
            f"  {street['sequence']} ({street['split']}): seed {street['seed']}, "
            f"drift x{street['drift']:g}, "
            f"{street['lanes_per_direction']} lane(s) each way, "
            f"heading ±{street['heading_amplitude_deg']:g}°"
        )
    return "\n".join(lines)
