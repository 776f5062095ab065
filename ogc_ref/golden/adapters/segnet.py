"""Golden adapters for ogc_ref.segnet (see adapters/__init__.py for the contract)."""

ADAPTERS: dict = {}
