"""Golden adapters for ogc_ref.icp (see adapters/__init__.py for the contract)."""

ADAPTERS: dict = {}
