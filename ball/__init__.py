"""Problem 4's ball images: the renderer (``render``), the learned detector (``detector``),
its observation noise file (``noise``) and the image statistics against the course's
images (``stats``). Imports ``common/`` and the tooling (``pset4/``); the problems import
it only inside their stage functions."""
