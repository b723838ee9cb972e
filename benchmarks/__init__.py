"""Speed benchmarks of the three controllers and of a cvxpy peer (`python -m benchmarks`).

Not part of the installed package: run from the repository root. See benchmarks/README.md.
"""
