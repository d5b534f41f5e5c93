"""The GT-DDP iteration over a batch: `solve`, its per-member state, step rule and adaptive regularisation."""
