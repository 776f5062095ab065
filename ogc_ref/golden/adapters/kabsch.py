"""Golden adapters for ogc_ref.kabsch (see adapters/__init__.py for the contract)."""

ADAPTERS: dict = {}
