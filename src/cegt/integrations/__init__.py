"""Bridges from cegt to other simulators (highway-env: `cegt.integrations.highway_env`)."""
