"""openral benchmarks: programs that print a table and write JSON.

Each measures its baseline in the same run and reports the ratio.
"""
