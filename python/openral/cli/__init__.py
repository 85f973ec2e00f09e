"""openral command line."""
