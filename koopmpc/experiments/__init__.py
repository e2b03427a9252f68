"""The paper's experiments and their closed-loop extension, as library functions.

Each module runs one study on data or a plant and returns plain result objects (and writes
figures through :mod:`koopmpc.plotting` when asked); :mod:`koopmpc.reproduce` chains them.
"""
