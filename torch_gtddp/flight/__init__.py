"""Closed-loop flights: controllers, truth simulators, the runner between them, and the bridge to rotorpy."""
