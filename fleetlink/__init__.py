"""The transport layer every fleet process shares: Zenoh session set-up and configuration,
keys, the event queue that callbacks only fill, liveliness, credentials and the key pipe,
and the option parsers that the orchestrator, the agents and the plant all use.

It imports the pure core (`ildmpc`) and zenoh, never a process shell (agents, plant,
orchestrator), so that no process reaches into another for its networking.
"""
