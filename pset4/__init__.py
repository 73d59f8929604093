"""The tooling of PSET 4: the ``pset4`` command and what it needs (paths, safe I/O, errors).

``cli`` (the command), ``paths`` (data/ and outputs/), ``io`` (validating loaders, atomic
writes, metrics.json), ``errors`` (the user errors printed as one line), ``device`` (CPU
or GPU, threads), ``notebook`` (the notebooks' helpers), ``report`` and ``autograder``
(the PDF and the archive). The problems import these only inside their stage functions:
the autograder's archive holds none of them.
"""
