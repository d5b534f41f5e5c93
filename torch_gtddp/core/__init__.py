"""The shared core: the problem, options, results, derivatives, and the one-knot saddle point with Remark 2."""
