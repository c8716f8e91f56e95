"""File formats and their validators, below every package that reads them.

:mod:`formats.fields` holds the typed JSON readers and geometry checks (one-line errors naming the
field, the value and the unit); :mod:`formats.scene_file` turns scene JSON into the check-free
:class:`render.scene.Scene` pytrees (docs/scene.md). ``fit``, ``data_synth`` and the command line
(``shadowfit``) import them from here; :mod:`shadowfit.scene_file` re-exports the scene-file API.
"""
