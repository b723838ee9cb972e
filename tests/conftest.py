"""Test-session set-up shared by every test module."""

from ildmpc.threads import single_threaded_blas

# One BLAS thread, as every entry point of the fleet has: on a shared 2-core machine a BLAS
# pool per pytest process made a 200-input least-squares check take 20–50 s instead of 1 s.
# Runs before any test module imports numpy (ildmpc.threads imports only os).
single_threaded_blas()
