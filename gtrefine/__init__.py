"""gtrefine: drift-reduced ground truth for SemanticKITTI scene completion."""

__version__ = "0.1.0"
