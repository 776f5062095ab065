"""Golden adapters for ogc_ref.data (see adapters/__init__.py for the contract)."""

ADAPTERS: dict = {}
