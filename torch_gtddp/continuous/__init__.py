"""Continuous-time GT-DDP (Sec. II): the value ODEs, the forward passes, and their batched integration."""
