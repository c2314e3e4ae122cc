"""teleop: the telemanipulation pipeline (master, slave controller, plant over zenoh).

Not built yet; the model it will run on is :mod:`cbr`.
"""
