"""The paper's experiments and their closed-loop extension, as library functions.

Each module runs one study on data or a plant and returns plain result objects (and writes
figures through :mod:`koopmpc.plotting` when asked); :mod:`koopmpc.reproduce` chains them on
one :class:`~koopmpc.experiments.context.StudyContext`, handing each study's typed results to the
next (:mod:`koopmpc.experiments.context`). Parallel work goes through
:func:`koopmpc.parallel.run_tasks`; the arm is described by :class:`koopmpc.plants.ArmSpec`.
"""
