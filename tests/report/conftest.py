"""Fixtures of the reporters' tests."""

from tests.report.report_fixtures import parser  # noqa: F401  (a fixture, found by name)
