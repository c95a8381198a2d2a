"""Dataset readers: one module a dataset (SemanticKITTI, a folder of scans), chosen by name."""
