"""Fixtures shared by several test modules."""

from tests.cli_support import single_plan  # noqa: F401  (a module-scoped fixture, exported to every test module)
