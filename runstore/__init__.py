"""The run store: a run directory's SQLite iteration memory and its metadata, written by the
orchestrator and read back by the views and by `resume`.

It sits below both the orchestrator and the views, so that the views never import the
orchestrator. Imports the pure core and sqlite3 only.
"""
