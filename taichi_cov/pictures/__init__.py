"""Pictures of a results folder: matplotlib figures (:mod:`.plots`), GIF animations (:mod:`.animate`), the
HTML report (:mod:`.report`) and its interactive 3-D view (:mod:`.view3d`).

Readers only: they take what :class:`taichi_cov.files.results.RunData` reads and may import files, the
model and the protocol's constants; never the step, the kernels' runtime, studies or the CLI.
"""
