"""Everything gtrefine reads and writes: shards, logs, manifests, atomic writes, provenance."""
