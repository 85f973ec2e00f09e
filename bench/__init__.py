"""openral benchmarks: programs that print a table and write JSON (baselines measured in the same run)."""
