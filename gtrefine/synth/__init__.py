"""Synthetic SemanticKITTI-like sequences with known truth: a procedural street scanned by a
simulated 64-beam LiDAR, drifting written poses, the true poses and the true static surfaces.

``synthesize(root, seq, frames, seed, config)`` writes ``root/sequences/SS``; see docs/synthetic.md.
"""

from gtrefine.synth.config import SynthConfig, load_synth_config
from gtrefine.synth.drift import drift_summary, format_summary
from gtrefine.synth.sequence import sequence_drift, synthesize

__all__ = [
    "SynthConfig",
    "load_synth_config",
    "synthesize",
    "sequence_drift",
    "drift_summary",
    "format_summary",
]
