"""Test-suite plugins: the service/worker fixtures backed by the real PostgreSQL and Redis servers."""

pytest_plugins = ["service_support"]
