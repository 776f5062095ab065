"""Golden adapters for ogc_ref.losses (see adapters/__init__.py for the contract)."""

ADAPTERS: dict = {}
