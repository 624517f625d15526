"""Today's batch kernel frozen before issue 18 (bench/world.py's baseline); see docs/benchmarks.md."""
