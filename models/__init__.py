"""Ready-made games: the pendulum and quadrotor models, their costs, and the problems by name (`registry`)."""
