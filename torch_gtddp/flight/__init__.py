"""Closed-loop flights: controllers, truth simulators, and the runner between them."""
