"""The HTTP API tests (a package, so that its conftest is not the tests' own ``conftest``)."""
