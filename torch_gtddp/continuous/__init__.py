"""Continuous-time GT-DDP (Sec. II): the value ODEs and forward passes, integrated knot to knot."""
