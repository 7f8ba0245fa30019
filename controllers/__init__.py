"""Control laws, registered under the ``taichi_cov.controllers`` entry-point group."""
