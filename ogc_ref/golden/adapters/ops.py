"""Golden adapters for ogc_ref.ops (see adapters/__init__.py for the contract)."""

ADAPTERS: dict = {}
