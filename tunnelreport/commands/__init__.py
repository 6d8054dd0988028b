"""CLI command modules: each has register(app) and imports heavy modules lazily."""
