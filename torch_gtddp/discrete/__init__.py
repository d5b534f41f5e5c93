"""Discrete-time GT-DDP (Sec. III): the Theta recursion, its rollouts and step maps."""
