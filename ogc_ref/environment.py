"""What the last bits of a result depend on: Python, the numerical packages, the BLAS runtimes.

The same seed gives the same numbers with the same versions and builds; another NumPy or OpenBLAS
build may round a matmul differently, and training amplifies that. `ogc-ref demo` records this
in results.json.
"""

from __future__ import annotations

__all__ = ["fingerprint"]


def fingerprint() -> dict:
    """The versions that decide the last bits of results.json: Python, the numerical packages and
    the BLAS/OpenMP runtimes loaded (with their thread counts). The same seed gives the same
    results with the same versions; another NumPy or OpenBLAS build may round differently, and
    training amplifies that."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    from threadpoolctl import threadpool_info

    out = {"python": platform.python_version(), "machine": platform.machine()}
    for pkg in ("ogc-ref", "numpy", "scipy", "autograd", "scikit-learn"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:  # a checkout on sys.path without an install
            out[pkg] = None
    out["blas"] = sorted(
        ({k: i.get(k) for k in ("internal_api", "version", "num_threads")} for i in threadpool_info()),
        key=lambda d: (str(d["internal_api"]), str(d["version"])),
    )
    return out
