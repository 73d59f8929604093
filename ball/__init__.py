"""Problem 4's machinery: the renderer (``render``), the data sets on disk (``dataset``) and
the worker processes that render them (``pool``), the learned detector (``detector``,
``silhouette``), its observation noise (``noise``), the numbers and figures of parts a-d
(``evaluation``, ``figures``) and the image statistics against the course's images
(``stats``). Imports the graded ``p4``, ``common/`` and the tooling's ground floor
(``pset4.paths``, ``atomic``, ``reads``, ``errors``, ``device``); the stage
``stages.p4_ball`` drives it."""
