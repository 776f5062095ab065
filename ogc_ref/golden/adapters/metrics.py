"""Golden adapters for ogc_ref.metrics (see adapters/__init__.py for the contract)."""

ADAPTERS: dict = {}
