"""The tooling of PSET 4: the ``pset4`` command and what it stands on.

The commands: ``cli`` (the command), ``notebook`` (the notebooks' helpers), ``report`` and
``autograder`` (the PDF and the archive); they reach the problems through ``stages``. The
ground floor, which the stages and the machinery use: ``paths`` (every folder, read at
call time), ``atomic`` (atomic writes), ``reads`` (validated reads), ``metrics``
(outputs/metrics.json), ``errors`` (the user errors printed as one line) and ``device``
(CPU or GPU, threads). The graded files import none of it: the autograder's archive holds
none of it.
"""
