"""rotorpy, the truth simulator, as the runner and the training stack both reach it: its vehicles and winds.

rotorpy itself is imported only where a function needs it (it is the optional ``sim`` extra).
"""
