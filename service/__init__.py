"""The qshape service: HTTP API, persistence and the `qshape` command line."""
