"""Learned quadrotor dynamics from flight logs: logs, the rotorpy truth simulator, model, training, evaluation."""
