"""What a run leaves on disk, and the readers of it.

- :mod:`.checkpoint`: the run's whole state, code-free and atomic; :mod:`.results`: the results folder
  (writing it, locking it, :class:`~.results.RunData` reading it back); :mod:`.export`: PLY, .mat and mesh
  exports; :mod:`.npz_headers`: the archive guard (headers and sizes checked before a member is read).

May import: the scenario, the domain, the plug-in registry, the protocol's constants, the model and errors;
never the step (the step writes files, files do not run steps), pictures, studies or the CLI.
:mod:`.npz_headers` sits lower still (it imports only errors): the scenario loader reads archives through it.
"""
