"""Everything that reads a run, live or stored, and never drives one: the terminal dashboard,
`watch`, `report` and its figures.

Imports the core, the transport layer (`fleetlink`) and the run store (`runstore`), never the
orchestrator.
"""
