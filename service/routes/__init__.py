"""HTTP routes: ``/v1/datasets``, ``/v1/jobs`` (with artifacts and encode), and the probes."""
