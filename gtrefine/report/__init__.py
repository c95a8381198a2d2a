"""Reports on builds: scores against truth, renders, text tables."""
