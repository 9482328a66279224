"""Scripted operators for ``farside demo --scenario ...`` and their scoring.

These are not services: they play the person at the local site (sending the same Zenoh
messages a person's console would) and score the outcome against the simulator's ground
truth. They and the tests are the only readers of the ``sim/truth`` key.
"""
